"""The case file: schema, validation, and loading of the images it names.

Everything is validated before any work: keys and values (with the file and field path in every
message), then the images and their geometry. Relative paths resolve against the case file's
folder. The label map must lie on the CT's physical grid; the same grid stored with permuted or
flipped axes is reordered exactly (no interpolation) and a note says so.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
from scipy import ndimage
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from errormodels.base import SourceContext

from .budget import Budget, load_budget
from .engine import Settings
from .errors import InputError
from .geometry import Grid, reorient_to
from .imageio import read_image
from .preservation import trials_to_certify
from .schema import FieldError, load_yaml, validate

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


Probability = Annotated[float, Field(gt=0.0, lt=1.0)]


class StructureSpec(_Strict):
    name: str
    label: int | None = Field(default=None, ge=1)
    file: str | None = None
    preservation: Union[Probability, list[Probability]]   # one level, or nested levels
    penalty_weights: list[Annotated[float, Field(ge=0.0)]] | None = None

    @field_validator("preservation")
    @classmethod
    def _levels(cls, v):
        if isinstance(v, list):
            if not v:
                raise ValueError("give at least one preservation level")
            if sorted(set(v)) != list(v):
                raise ValueError("nested levels must be strictly increasing (inner = less strict)")
        return v

    @model_validator(mode="after")
    def _weights(self):
        n = len(self.preservation) if isinstance(self.preservation, list) else 1
        if self.penalty_weights is not None and len(self.penalty_weights) != n:
            raise FieldError(("penalty_weights",), f"give one weight per preservation level ({n})")
        return self

    @field_validator("name")
    @classmethod
    def _name(cls, v):
        if not NAME_RE.match(v):
            raise ValueError("use letters, digits, '_', '-' or '.' (it names output files)")
        return v

    @model_validator(mode="after")
    def _one_source(self):
        if (self.label is None) == (self.file is None):
            raise ValueError("give exactly one of 'label' (a value of the label map) or 'file' (a 0/1 mask)")
        return self


class TargetSpec(_Strict):
    label: int | None = Field(default=None, ge=1)
    file: str | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if (self.label is None) == (self.file is None):
            raise ValueError("give exactly one of 'label' or 'file'")
        return self


class SimulationSpec(_Strict):
    trials: int = Field(default=20000, ge=100, le=10_000_000)
    validation_trials: int | None = Field(default=None, ge=100, le=100_000_000)
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    add_fraction: float = Field(default=0.05, gt=0.0, le=1.0)
    max_iterations: int = Field(default=500, ge=1)
    connectivity: Literal[6, 18, 26] = 26
    burr_radius_mm: float = Field(default=0.0, ge=0.0, le=50.0)
    certify: bool = True
    region: Literal["structure", "target"] = "structure"
    method: Literal["monte_carlo", "analytic"] = "monte_carlo"


class CaseSpec(_Strict):
    name: str | None = None
    image: str
    labels: str | None = None
    structures: list[StructureSpec] = Field(min_length=1)
    target: TargetSpec | None = None
    errors: Union[str, dict]
    simulation: SimulationSpec = Field(default_factory=SimulationSpec)
    output: str | None = None

    @model_validator(mode="after")
    def _unique_names(self):
        seen = set()
        for i, s in enumerate(self.structures):
            if s.name in seen:
                raise FieldError(("structures", i, "name"), f"structure name '{s.name}' is used twice")
            seen.add(s.name)
        return self


@dataclass
class Structure:
    name: str
    index: int                 # position in the case file
    label: int                 # value used in combined outputs
    levels: list[float]        # wanted preservation, ascending (one unless nested)
    mask: np.ndarray           # bool on the CT grid
    weights: list[float] = field(default_factory=list)   # penalty weight per level (H 25)

    @property
    def preservation(self) -> float:
        """The strictest level (the outer margin)."""
        return self.levels[-1]

    @property
    def voxels(self) -> int:
        return int(self.mask.sum())


@dataclass
class Case:
    path: Path
    spec: CaseSpec
    name: str
    grid: Grid
    image: np.ndarray
    structures: list[Structure]
    target: np.ndarray | None
    budget: Budget
    settings: Settings
    output: Path
    notes: list[str] = field(default_factory=list)
    inputs: dict = field(default_factory=dict)    # role -> resolved path


def _resolve(base: Path, value: str) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else (base / p)


def _on_ct_grid(array: np.ndarray, grid: Grid, ct: Grid, what: str, source: str, fieldname: str,
                notes: list[str]) -> np.ndarray:
    if grid.matches(ct):
        return array
    moved = reorient_to(array, grid, ct)
    if moved is not None:
        notes.append(f"{what}: stored with permuted/flipped axes against the CT; reordered exactly "
                     "(no interpolation)")
        return moved
    raise InputError(source, f"{what} is not on the CT's physical grid.\n  CT:    {ct.describe()}\n"
                             f"  {what}: {grid.describe()}", fieldname)


def load_case(path: Path, output: Path | None = None, trials: int | None = None,
              seed: int | None = None, method: str | None = None) -> Case:
    """Validate the case file and everything it names; load images. Writes nothing."""
    path = Path(path)
    src = str(path)
    data = load_yaml(path, "case file")
    spec: CaseSpec = validate(CaseSpec, data, src)
    base = path.parent
    notes: list[str] = []
    inputs = {"case": path}

    image_path = _resolve(base, spec.image)
    ct, ct_grid = read_image(image_path, "CT image", f"{src}: image")
    inputs["image"] = image_path
    if np.issubdtype(ct.dtype, np.floating):
        bad = ~np.isfinite(ct)
        if bad.any():
            first = np.argwhere(bad)[0]
            raise InputError(src, f"CT {image_path} has {int(bad.sum())} NaN or infinite voxels "
                                  f"(first at index {tuple(int(v) for v in first)})", "image")

    labels = None
    if spec.labels is not None:
        labels_path = _resolve(base, spec.labels)
        arr, grid = read_image(labels_path, "label map", f"{src}: labels")
        inputs["labels"] = labels_path
        if np.issubdtype(arr.dtype, np.floating):
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise InputError(src, f"label map {labels_path} holds non-integer values", "labels")
        labels = _on_ct_grid(arr, grid, ct_grid, "label map", src, "labels", notes)

    def mask_of(item, where: str, what: str) -> np.ndarray:
        if item.label is not None:
            if labels is None:
                raise InputError(src, "a 'label' needs the case's 'labels' map", f"{where}.label")
            m = labels == item.label
            if not m.any():
                present = [int(v) for v in np.unique(labels) if v != 0][:30]
                raise InputError(src, f"label {item.label} does not occur in the label map "
                                      f"(present: {present})", f"{where}.label")
            return m
        fpath = _resolve(base, item.file)
        arr, grid = read_image(fpath, f"{what} mask", f"{src}: {where}.file")
        inputs[f"{where}.file"] = fpath
        arr = _on_ct_grid(arr, grid, ct_grid, f"{what} mask", src, f"{where}.file", notes)
        m = arr != 0
        if not m.any():
            raise InputError(src, f"mask {fpath} is empty (no non-zero voxel)", f"{where}.file")
        return m

    structures = []
    used = {s.label for s in spec.structures if s.label is not None}
    next_label = max(used, default=0) + 1
    for i, s in enumerate(spec.structures):
        m = mask_of(s, f"structures[{i}]", f"structure '{s.name}'")
        if s.label is not None:
            lab = s.label
        else:
            lab, next_label = next_label, next_label + 1
        levels = list(s.preservation) if isinstance(s.preservation, list) else [s.preservation]
        structures.append(Structure(s.name, i, lab, levels, m, list(s.penalty_weights or [1.0] * len(levels))))

    target = mask_of(spec.target, "target", "target") if spec.target is not None else None

    budget = load_budget(spec.errors, path, SourceContext(grid=ct_grid, image=ct, base_dir=base))
    if isinstance(spec.errors, str):
        inputs["errors"] = Path(budget.source_file)
    for i, source in enumerate(budget.sources):
        for k, f in enumerate(source.input_files):
            inputs[f"errors.sources[{i}].file{k + 1}"] = Path(f)

    sim = spec.simulation
    settings = Settings(trials=trials or sim.trials, validation_trials=sim.validation_trials,
                        seed=sim.seed if seed is None else seed, add_fraction=sim.add_fraction,
                        max_iterations=sim.max_iterations, connectivity=sim.connectivity,
                        burr_radius_mm=sim.burr_radius_mm, certify=sim.certify, region=sim.region,
                        method=method or sim.method)
    for i, s in enumerate(structures):
        n_valid = settings.validation_count(s.preservation)
        if n_valid < trials_to_certify(s.preservation, settings.confidence):
            raise InputError(src, f"{n_valid} validation trials can never certify {s.preservation} "
                                  f"(even with no failure; at least "
                                  f"{trials_to_certify(s.preservation, settings.confidence)} are needed)",
                             "simulation.validation_trials")
    if min(ct_grid.size) < 2:
        raise InputError(src, f"the CT must be 3-D with at least 2 voxels along every axis (size {ct_grid.size})",
                         "image")
    if sim.region == "target" and target is None:
        raise InputError(src, "region 'target' needs a 'target' in the case", "simulation.region")
    name = spec.name or path.stem
    out = output if output is not None else (_resolve(base, spec.output) if spec.output
                                             else base / "out" / name)
    return Case(path, spec, name, ct_grid, ct, structures, target, budget, settings, Path(out), notes, inputs)


def sha256_of(path: Path) -> str:
    """SHA-256 of a file, or of a folder's files (sorted names and contents) for a DICOM series."""
    h = hashlib.sha256()
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def work_estimate(case: Case) -> dict:
    """Rough work figures for `margin check`: shell sizes and voxel-trial evaluations per layer."""
    out = {}
    for s in case.structures:
        shell = ndimage.binary_dilation(s.mask, structure=ndimage.generate_binary_structure(3, 3)) & ~s.mask
        n_valid = case.settings.validation_count(s.preservation)
        out[s.name] = {"first_shell_voxels": int(shell.sum()),
                       "evaluations_per_layer": int(shell.sum()) * 2 * case.settings.trials,
                       "validation_trials": n_valid,
                       "validation_trials_floor": int(math.ceil(3.0 / (1.0 - s.preservation)))}
    return out
