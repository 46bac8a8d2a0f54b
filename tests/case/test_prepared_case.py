"""A loaded case is never changed: `prepare` returns a new PreparedCase with what its checks found,
and every override (a command's trials, seed, a tunnel's burr) goes into `prepare`, so the memory
guard and the linearity check see the settings that run."""

import dataclasses

import pytest

from margins.case.model import PreparedCase, load_case
from margins.engine import memory
from margins.service import plan_case, prepare
from tests import casekit


def test_load_case_is_frozen_and_prepare_returns_a_new_case(tmp_path):
    case_file = casekit.write_case(tmp_path / "case")
    loaded = load_case(case_file)
    with pytest.raises(dataclasses.FrozenInstanceError):
        loaded.settings = loaded.settings          # type: ignore[misc]
    prepared = prepare(case_file, tmp_path / "out")
    assert isinstance(prepared, PreparedCase) and prepared is not loaded
    assert isinstance(prepared.notes, tuple) and isinstance(prepared.calibration, tuple)
    assert {f.name for f in dataclasses.fields(prepared)} == {f.name for f in dataclasses.fields(loaded)}
    with pytest.raises(TypeError, match="what prepare returned"):
        plan_case(loaded)


def _guarded_settings(monkeypatch) -> list:
    seen = []
    real = memory.guard

    def spy(case, model, source, workers=1):
        seen.append(case.settings)
        return real(case, model, source, workers)
    monkeypatch.setattr(memory, "guard", spy)
    return seen


def test_a_trajectory_prepares_its_case_with_the_burr_it_runs_with(tmp_path, monkeypatch):
    """The tunnel holds the drill's radius, so the hit test adds no burr: the guard saw the case's
    burr_radius_mm (0.4 mm) before, though the check ran with 0."""
    from margins.certify.trajectory import run_trajectory
    case_file = casekit.write_case(tmp_path / "case", simulation={"trials": 600, "burr_radius_mm": 0.4})
    seen = _guarded_settings(monkeypatch)
    c = load_case(case_file)
    lo = c.grid.index_to_physical([[20.0, 12.0, 12.0]])[0]
    hi = c.grid.index_to_physical([[20.0, 12.0, 2.0]])[0]
    report = run_trajectory(case_file, ",".join(map(str, lo)), ",".join(map(str, hi)), 1.0, output=tmp_path / "t")
    assert [s.burr_radius_mm for s in seen] == [0.0]
    assert any("burr_radius_mm (0.4 mm) is not added" in n for n in report.notes)


def test_sensitivity_prepares_its_case_with_the_trials_its_variants_run_with(tmp_path, monkeypatch):
    from margins.studies.sensitivity import sensitivity_case
    case_file = casekit.write_case(tmp_path / "case", simulation={"trials": 20000})
    seen = _guarded_settings(monkeypatch)
    result, folder = sensitivity_case(case_file, trials=400, output=tmp_path / "s")
    assert [s.trials for s in seen] == [400] and result["trials"] == 400
    assert (folder / "sensitivity.json").is_file()
