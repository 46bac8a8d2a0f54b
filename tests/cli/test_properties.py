"""Property-based planning: random small cases never break the contract.

Random grid (12-20 voxels per axis, spacing 0.3-1.0 mm per axis, a random rotation from Euler
angles, sometimes improper, a random origin), one or two random sphere / box structures, an
optional random target box (a mask file, free to overlap the structures), random shared and/or
per-point Gaussian errors (0.05-0.5 mm per axis), random preservation 0.8-0.99, connectivity,
iteration cap and trial counts. The full `margin plan` runs in process and must:

* end with exit 0 or 3 and no exception;
* write every documented file, each on the CT's exact grid (size, spacing, origin, direction);
* keep every margin disjoint from its structure, its thickness map zero outside the margin;
* give margins.nii.gz only structure labels, exactly on the union of the margins, each voxel the
  label of a structure whose margin holds it (the strictest one);
* keep trimmed target within the target, free of every structure and margin, and
  removed_from_target = target minus trimmed target; the report's counts agree with the files.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

try:
    from tests import casekit as ck
except ImportError:  # tests/ run as plain folder
    import casekit as ck
from cli.app import app

runner = CliRunner()


def rotation(angles_deg, flip: bool) -> np.ndarray:
    """Rz(a) Ry(b) Rx(c); with `flip`, the last axis reversed (an improper direction)."""
    a, b, c = np.radians(angles_deg)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rx = np.array([[1, 0, 0], [0, np.cos(c), -np.sin(c)], [0, np.sin(c), np.cos(c)]])
    r = rz @ ry @ rx
    if flip:
        r[:, 2] *= -1
    return r


@st.composite
def cases(draw):
    size = tuple(draw(st.integers(12, 20)) for _ in range(3))
    spacing = tuple(round(draw(st.floats(0.3, 1.0)), 3) for _ in range(3))
    angles = tuple(draw(st.floats(0.0, 360.0)) for _ in range(3))
    flip = draw(st.booleans())
    origin = tuple(round(draw(st.floats(-50, 50)), 2) for _ in range(3))
    shapes = []
    for _ in range(draw(st.integers(1, 2))):
        kind = draw(st.sampled_from(["sphere", "box"]))
        centre = tuple(draw(st.integers(2, n - 3)) for n in size)
        if kind == "sphere":
            shapes.append(("sphere", centre, round(draw(st.floats(0.4, 2.5)), 2)))
        else:
            shapes.append(("box", centre, tuple(draw(st.integers(0, 2)) for _ in range(3))))
    target = None
    if draw(st.booleans()):
        lo = tuple(draw(st.integers(0, n - 2)) for n in size)
        hi = tuple(draw(st.integers(a + 1, min(n, a + 10))) for a, n in zip(lo, size, strict=True))
        target = (lo, hi)
    sources = []
    for coupling in ("shared", "per_point"):
        if draw(st.booleans()) or (coupling == "per_point" and not sources):
            sigma = [round(draw(st.floats(0.05, 0.5)), 3) for _ in range(3)]
            sources.append({"type": "gaussian", "sigma_mm": sigma, "coupling": coupling})
    preservation = [round(draw(st.floats(0.8, 0.99)), 3) for _ in shapes]
    trials = draw(st.integers(200, 400))
    return {"size": size, "spacing": spacing, "direction": rotation(angles, flip), "origin": origin,
            "shapes": shapes, "target": target, "sources": sources, "preservation": preservation,
            "trials": trials, "connectivity": draw(st.sampled_from([6, 18, 26])),
            "add_fraction": draw(st.sampled_from([0.2, 0.35, 0.5])),
            "max_iterations": draw(st.sampled_from([2, 5, 40])), "seed": draw(st.integers(0, 2**31))}


def paint(c: dict) -> tuple[np.ndarray, list[np.ndarray], np.ndarray | None]:
    size, spacing = c["size"], np.asarray(c["spacing"])
    idx = np.indices(size).transpose(1, 2, 3, 0)
    lab = np.zeros(size, np.uint8)
    for n, (kind, centre, par) in enumerate(c["shapes"]):
        if kind == "sphere":
            m = np.linalg.norm((idx - np.asarray(centre)) * spacing, axis=-1) <= par
        else:
            m = np.all(np.abs(idx - np.asarray(centre)) <= np.asarray(par), axis=-1)
        lab[m] = n + 2
        lab[centre] = n + 2           # never empty, even when a later shape covers most of it
    for n, (_, centre, _) in enumerate(c["shapes"]):
        lab[centre] = n + 2
    structures = [lab == n + 2 for n in range(len(c["shapes"]))]
    target = None
    if c["target"] is not None:
        lo, hi = c["target"]
        target = np.zeros(size, bool)
        target[tuple(slice(a, b) for a, b in zip(lo, hi, strict=True))] = True
    return lab, structures, target


def write(folder: Path, c: dict, lab: np.ndarray, target) -> Path:
    geo = dict(spacing=c["spacing"], origin=c["origin"], direction=tuple(c["direction"].ravel()))
    ck.write_image(folder / "ct.nii.gz", np.where(lab > 0, 300, -700).astype(np.int16), **geo)
    ck.write_image(folder / "labels.nii.gz", lab, **geo)
    pmax = max(c["preservation"])
    data = {"name": "prop", "image": "ct.nii.gz", "labels": "labels.nii.gz",
            "structures": [{"name": f"s{n}", "label": n + 2, "preservation": p}
                           for n, p in enumerate(c["preservation"])],
            "errors": {"sources": c["sources"]},
            "simulation": {"trials": c["trials"],
                           "validation_trials": max(c["trials"], int(math.ceil(4.0 / (1.0 - pmax)))),
                           "seed": c["seed"], "add_fraction": c["add_fraction"],
                           "max_iterations": c["max_iterations"], "connectivity": c["connectivity"]}}
    if target is not None:
        ck.write_image(folder / "target.nii.gz", target.astype(np.uint8), **geo)
        data["target"] = {"file": "target.nii.gz"}
    return ck.write_yaml(folder / "case.yaml", data)


def same_grid(a: sitk.Image, b: sitk.Image) -> bool:
    return (a.GetSize() == b.GetSize() and np.allclose(a.GetSpacing(), b.GetSpacing(), rtol=1e-6, atol=1e-6)
            and np.allclose(a.GetOrigin(), b.GetOrigin(), atol=1e-4)
            and np.allclose(a.GetDirection(), b.GetDirection(), atol=1e-6))


@pytest.mark.slow
@settings(max_examples=15, deadline=None, database=None, print_blob=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases())
def test_random_cases_plan_within_the_contract(c):
    assume(len({centre for _, centre, _ in c["shapes"]}) == len(c["shapes"]))
    lab, structures, target = paint(c)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        case = write(folder, c, lab, target)
        out = folder / "out"
        r = runner.invoke(app, ["plan", str(case), "-o", str(out), "-q"])
        assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
        assert "Traceback" not in r.stdout + r.stderr
        assert r.exit_code in (0, 3), r.stdout + r.stderr
        rep = json.loads((out / "report.json").read_text())
        event(f"exit {r.exit_code}")
        event("some margin non-empty" if any(s["margin_voxels"] for s in rep["structures"])
              else "all margins empty")
        assert rep["all_reached"] == (r.exit_code == 0)

        names = [f"s{n}" for n in range(len(structures))]
        expected = {f"{kind}_{n}.nii.gz" for n in names for kind in ("margin", "thickness")}
        expected |= {"margins.nii.gz", "report.json", "report.md"}
        if target is not None:
            expected |= {"target_trimmed.nii.gz", "removed_from_target.nii.gz"}
        present = {p.name for p in out.iterdir()}
        assert expected <= present                     # documented files (others may be added)
        assert {n for n in present if n.startswith(("margin_", "thickness_")) and n.endswith(".nii.gz")} == \
            {n for n in expected if n.startswith(("margin_", "thickness_"))}
        if target is None:
            assert not present & {"target_trimmed.nii.gz", "removed_from_target.nii.gz"}
        assert [p.name for p in folder.iterdir() if p.name.startswith(".")] == []

        ct = sitk.ReadImage(str(folder / "ct.nii.gz"))
        arrays = {}
        for f in sorted(out.glob("*.nii.gz")):
            img = sitk.ReadImage(str(f))
            assert same_grid(img, ct), (f.name, img.GetSize(), img.GetSpacing(), img.GetOrigin(),
                                        img.GetDirection(), ct.GetDirection())
            arrays[f.name] = np.transpose(sitk.GetArrayFromImage(img), (2, 1, 0))

        union = np.zeros(lab.shape, bool)
        taken = np.zeros(lab.shape, bool)
        for n, (name, S) in enumerate(zip(names, structures, strict=True)):
            M = arrays[f"margin_{name}.nii.gz"]
            assert set(np.unique(M)) <= {0, 1}
            M = M > 0
            assert not (M & S).any(), name
            th = arrays[f"thickness_{name}.nii.gz"]
            assert np.all(th[~M] == 0) and np.all(th >= 0), name
            entry = rep["structures"][n]
            assert entry["name"] == name and entry["margin_voxels"] == int(M.sum())
            assert entry["structure_voxels"] == int(S.sum())
            assert (f"margin_{name}.stl" in present) == bool(M.any()), name    # a mesh of every non-empty margin
            union |= M
            taken |= M | S
        combined = arrays["margins.nii.gz"]
        labels = {n + 2 for n in range(len(structures))}
        assert set(np.unique(combined)) <= labels | {0}
        assert np.array_equal(combined > 0, union)
        for n, name in enumerate(names):
            here = combined == n + 2
            assert np.all(arrays[f"margin_{name}.nii.gz"][here] > 0)
            p = c["preservation"][n]
            for m, other in enumerate(names):      # no stricter structure's margin is overridden
                if c["preservation"][m] > p:
                    assert not (here & (arrays[f"margin_{other}.nii.gz"] > 0)).any()
        if target is not None:
            trimmed = arrays["target_trimmed.nii.gz"] > 0
            removed = arrays["removed_from_target.nii.gz"] > 0
            assert not (trimmed & ~target).any()
            assert not (trimmed & taken).any()
            assert np.array_equal(removed, target & ~trimmed)
            assert rep["target"]["voxels_before"] == int(target.sum())
            assert rep["target"]["voxels_after"] == int(trimmed.sum())
