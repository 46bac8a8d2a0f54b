"""Tiny synthetic cases for the CLI and validation tests.

`write_case(tmp_path, ...)` writes into `tmp_path`:

* ``ct.nii.gz``      a 24 x 24 x 24 CT, 0.5 mm spacing, direction diag(-1, -1, 1), origin
  (10, -20, 5) mm (so index and physical frames differ);
* ``labels.nii.gz``  a label map on the same grid: a sphere of radius 2 mm (label 2) and a target
  block (label 1) next to it;
* ``case.yaml``      the case file (budget inline or in ``budget.yaml``).

and returns the path of ``case.yaml``. Everything is small so a plan takes a second or two.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import SimpleITK as sitk
import yaml

# The repository (this file stays at the top of tests/, so the tests in its sub-folders need not
# count their own depth: `casekit.ROOT / "configs"`).
ROOT = Path(__file__).resolve().parents[1]

# The project's real data (a CT with organ labels, a DICOM series): beside the repository, not in
# it (docs/development.md). MARGIN_SHARED_DATA points elsewhere. Tests that read it are marked
# `needs_data` and skip with a reason where it is absent (tests/conftest.py).
SHARED_DATA = Path(os.environ.get("MARGIN_SHARED_DATA") or ROOT.parent / "shared" / "data")

SIZE = (24, 24, 24)
SPACING = (0.5, 0.5, 0.5)
ORIGIN = (10.0, -20.0, 5.0)
DIRECTION = (-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0)

SPHERE_LABEL = 2
TARGET_LABEL = 1
CENTRE = (12, 12, 12)       # sphere centre (index)
RADIUS_MM = 2.0

DEFAULT_STRUCTURES = [{"name": "nerve", "label": SPHERE_LABEL, "preservation": 0.9}]
DEFAULT_BUDGET = {"sources": [{"type": "gaussian", "name": "setup", "sigma_mm": 0.3, "coupling": "shared"}]}
DEFAULT_SIMULATION = {"trials": 400, "validation_trials": 1000, "seed": 0, "add_fraction": 0.2,
                      "max_iterations": 60}


def label_array() -> np.ndarray:
    """The label map in the Grid convention (array[i, j, k], i = image x)."""
    i, j, k = np.indices(SIZE)
    r2 = sum(((a - c) * s) ** 2 for a, c, s in zip((i, j, k), CENTRE, SPACING, strict=True))
    lab = np.zeros(SIZE, dtype=np.uint8)
    lab[(i >= 17) & (i < 22) & (j >= 6) & (j < 18) & (k >= 6) & (k < 18)] = TARGET_LABEL
    lab[r2 <= RADIUS_MM ** 2] = SPHERE_LABEL
    return lab


def ct_array(dtype=np.int16) -> np.ndarray:
    lab = label_array()
    ct = np.full(SIZE, -800, dtype=np.float64)
    ct[lab == TARGET_LABEL] = 1200.0
    ct[lab == SPHERE_LABEL] = 40.0
    return ct.astype(dtype)


def to_image(array: np.ndarray, spacing=SPACING, origin=ORIGIN, direction=DIRECTION) -> sitk.Image:
    img = sitk.GetImageFromArray(np.ascontiguousarray(np.transpose(array, (2, 1, 0))))
    img.SetSpacing(tuple(float(v) for v in spacing))
    img.SetOrigin(tuple(float(v) for v in origin))
    img.SetDirection(tuple(float(v) for v in direction))
    return img


def write_image(path: Path, array: np.ndarray, **geometry) -> Path:
    path = Path(path)
    sitk.WriteImage(to_image(array, **geometry), str(path), useCompression=True)
    return path


def write_yaml(path: Path, data) -> Path:
    path = Path(path)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def shared_gaussian_case(tmp_path: Path, lab: np.ndarray, geometry: dict, structures: list[dict], sigma: float,
                         simulation: dict, ct: np.ndarray | None = None) -> Path:
    """ct.nii.gz (1000 HU unless given), labels.nii.gz and case.yaml under one shared isotropic
    Gaussian of `sigma` mm, for closed-form tests; returns the case file."""
    tmp_path = Path(tmp_path)
    write_image(tmp_path / "ct.nii.gz", np.full(lab.shape, 1000, np.int16) if ct is None else ct, **geometry)
    write_image(tmp_path / "labels.nii.gz", lab, **geometry)
    return write_yaml(tmp_path / "case.yaml", {
        "image": "ct.nii.gz", "labels": "labels.nii.gz", "structures": structures,
        "errors": {"sources": [{"type": "gaussian", "sigma_mm": sigma, "coupling": "shared"}]},
        "simulation": simulation})


class _Delete:
    def __repr__(self):
        return "DELETE"


DELETE = _Delete()


def _merge(base: dict, extra: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        if v is DELETE:
            out.pop(k, None)
        elif isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def case_data(*, structures=None, budget=None, simulation=None, target=True, extra=None,
              errors="inline") -> dict:
    data = {"name": "tiny", "image": "ct.nii.gz", "labels": "labels.nii.gz",
            "structures": copy.deepcopy(DEFAULT_STRUCTURES if structures is None else structures)}
    if target is True:
        data["target"] = {"label": TARGET_LABEL}
    elif target:
        data["target"] = copy.deepcopy(target)
    data["errors"] = copy.deepcopy(DEFAULT_BUDGET if budget is None else budget) if errors == "inline" else errors
    data["simulation"] = copy.deepcopy(DEFAULT_SIMULATION if simulation is None else simulation)
    if extra:
        data = _merge(data, extra)
    return data


def write_case(tmp_path, *, structures=None, budget=None, simulation=None, target=True,
               ct_dtype=np.int16, extra=None, inline_budget=True, raw_yaml: str | None = None) -> Path:
    """Write the images and case.yaml into `tmp_path`; return the case file path.

    `budget` is the budget mapping; with `inline_budget=False` it goes to ``budget.yaml`` and the
    case names that file. `extra` is merged (recursively) into the case mapping; a key whose value
    is the sentinel `DELETE` is removed. `raw_yaml` replaces the case file text entirely.
    """
    tmp_path = Path(tmp_path)
    tmp_path.mkdir(parents=True, exist_ok=True)
    write_image(tmp_path / "ct.nii.gz", ct_array(ct_dtype))
    write_image(tmp_path / "labels.nii.gz", label_array())
    path = tmp_path / "case.yaml"
    if raw_yaml is not None:
        path.write_text(raw_yaml)
        return path
    if inline_budget:
        data = case_data(structures=structures, budget=budget, simulation=simulation, target=target,
                         extra=extra)
    else:
        write_yaml(tmp_path / "budget.yaml", DEFAULT_BUDGET if budget is None else budget)
        data = case_data(structures=structures, simulation=simulation, target=target, extra=extra,
                         errors="budget.yaml")
    write_yaml(path, data)
    return path


def tree(folder: Path) -> dict:
    """{relative path: bytes} of every file under `folder` (to prove nothing changed)."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def listing(folder: Path) -> set[str]:
    """Every path (files and folders, hidden ones too) under `folder`, relative."""
    folder = Path(folder)
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def flat(text: str) -> str:
    """`text` with every run of white space made one space (rich wraps long lines at 80 columns)."""
    return " ".join(str(text).split())


def read_array(path: Path) -> np.ndarray:
    """Voxels of an image file in the Grid convention (array[i, j, k])."""
    return np.transpose(sitk.GetArrayFromImage(sitk.ReadImage(str(path))), (2, 1, 0))


def geometry(path: Path) -> tuple:
    img = sitk.ReadImage(str(path))
    return img.GetSize(), img.GetSpacing(), img.GetOrigin(), img.GetDirection()


def stubborn_worker() -> None:
    """A pool call that ignores SIGTERM and never returns (tests/test_reliability.py: the driver
    must still end it)."""
    import signal as _signal
    import time as _time

    from margins.engine.pool import send_tick
    _signal.signal(_signal.SIGTERM, _signal.SIG_IGN)
    send_tick("started")
    while True:
        _time.sleep(0.05)


class _SlowFinaliser:
    def __del__(self):
        import time as _time
        _time.sleep(0.2)             # a SIGTERM lands here: inside a finaliser, unraisable


def finalising_worker() -> None:
    """A pool call that spends its time in finalisers (as a worker loading numba's kernels does in
    llvmlite's) and never returns (tests/cli/test_reliability.py: SIGTERM must still end it)."""
    from margins.engine.pool import send_tick
    send_tick("started")
    while True:
        _SlowFinaliser()


def valid_output(kind: str, path) -> dict:
    """An output file (report.json, verify.json, trajectory.json) read back, once it validates
    against the schema the package ships for it (jsonschema, independently of the models)."""
    import json

    import jsonschema

    from margins.outputs.schema import SCHEMA_DIR, SCHEMA_VERSION
    data = json.loads(Path(path).read_text())
    jsonschema.validate(data, json.loads((SCHEMA_DIR / f"{kind}.schema.json").read_text()))
    assert data["schema_version"] == SCHEMA_VERSION
    return data


def target_file_case(write_case, target: np.ndarray, sigma_mm: float, **simulation) -> Path:
    """The default case (via the `write_case` fixture) with `target` (bool on the grid) as its
    target file and one shared isotropic Gaussian of `sigma_mm`; `simulation` overrides."""
    case = write_case(target={"file": "target.nii.gz"},
                      budget={"sources": [{"type": "gaussian", "sigma_mm": sigma_mm, "coupling": "shared"}]},
                      simulation={**DEFAULT_SIMULATION, **simulation})
    write_image(case.parent / "target.nii.gz", target.astype(np.uint8))
    return case


RUNTIME_FIELDS = ("runtime_s", "created_utc")     # report.json's fields that differ run to run


def without_runtime(report: dict) -> dict:
    """report.json's content without the fields that differ run to run (two runs compare equal)."""
    return {k: v for k, v in report.items() if k not in RUNTIME_FIELDS}


STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])


def read_stl(path: Path) -> tuple[bytes, np.ndarray]:
    """A minimal binary STL reader, independent of margins.outputs.meshes: the 80-byte header and
    the triangles' records (normal, three vertices, attribute), the count checked against the size."""
    blob = Path(path).read_bytes()
    count = int(np.frombuffer(blob, "<u4", count=1, offset=80)[0])
    assert len(blob) == 84 + 50 * count
    return blob[:80], np.frombuffer(blob, STL_RECORD, count=count, offset=84)
