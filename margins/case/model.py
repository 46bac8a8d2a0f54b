"""The case: the structures, target, CT and error budget a case file names, loaded and checked.

Everything is validated before any work: keys and values (with the file and field path in every
message), then the images and their geometry. Relative paths resolve against the case file's
folder. The label map must lie on the CT's physical grid; the same grid stored with permuted or
flipped axes is reordered exactly (no interpolation) and a note says so. A target lying wholly
inside the structures is refused, one overlapping them noted (margins.case.overlap).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from errormodels.base import SourceContext
from margins.core.binomial import trials_to_certify
from margins.core.exceptions import InputError
from margins.core.geometry import Grid, reorient_to
from margins.io.images import read_image

from .budget import Budget, load_budget
from .overlap import target_overlap
from .placement import placement_fiducials, placement_gravity, placement_robot_base
from .schema import load_yaml, validate
from .settings import Settings
from .spec import CaseSpec

if TYPE_CHECKING:
    from margins.io.dicomseg_reader import SegLabels


@dataclass
class Structure:
    """A vital structure of a case and what it needs.

    Parameters
    ----------
    name : str
        Its name in the case file (output files are named after it).
    index : int
        Its position in the case file's `structures:`.
    label : int
        The value that stands for it in combined outputs (margins.nii.gz).
    levels : list of float
        Wanted preservation per nested level, ascending (a list of one for a single level).
    mask : numpy.ndarray
        bool on the CT's grid, index order (i, j, k).
    weights : list of float
        Haidegger's penalty weight per level.
    """

    name: str
    index: int                 # position in the case file
    label: int                 # value used in combined outputs
    levels: list[float]        # wanted preservation per nested level, ascending (a list of one)
    mask: np.ndarray           # bool on the CT grid
    weights: list[float] = field(default_factory=list)   # penalty weight per level (Haidegger 2019)

    @property
    def strictest(self) -> float:
        """The strictest level (the outer margin's)."""
        return self.levels[-1]

    @property
    def voxels(self) -> int:
        return int(self.mask.sum())


@dataclass(frozen=True)
class Case:
    """A loaded case (`load_case`): what `run_plan` plans.

    Parameters
    ----------
    path : Path
        The case file.
    spec : CaseSpec
        The validated file.
    name : str
        The case's name (the default output folder's).
    grid : Grid
        The CT's grid; every output lies on it.
    image : numpy.ndarray
        The CT in HU, index order (i, j, k).
    structures : list of Structure
        The vital structures, in file order.
    target : numpy.ndarray or None
        bool: the bone to drill, if the case names one.
    budget : Budget
        The error sources.
    settings : Settings
        The `simulation:` block with the command line's overrides.
    output : Path
        The output folder.
    notes, inputs, fiducials, robot_base, gravity, robot_base_info, calibration, dicom_series
        What loading and `prepare` found: notes for the report, every input file by role, the
        placement, the calibration check and the DICOM series the SEG output refers to.
    """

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
    notes: tuple[str, ...] = ()
    inputs: dict = field(default_factory=dict)    # role -> resolved path
    fiducials: np.ndarray | None = None           # placement.fiducials (LPS mm), if the case gives them
    robot_base: tuple | None = None               # placement.robot_base: (R, origin), if the case gives it
    gravity: np.ndarray | None = None             # placement.gravity_direction (image space)
    robot_base_info: dict | None = None           # an anchored base: the surface point, normal, anchor
    calibration: tuple[dict, ...] = ()            # per structure: the budget's calibration check (prepare)
    dicom_series: Path | None = None              # the CT's DICOM series, when margins.seg.dcm can reference it


@dataclass(frozen=True)
class PreparedCase(Case):
    """A case `margins.service.prepare` checked for planning: its output folder, memory, the
    linearisation of its sources, the budget's calibration and the DICOM series found usable,
    with what those checks noted. A new object: the loaded case is never changed.

    Parameters
    ----------
    path, spec, name, grid, image, structures, target, budget, settings, output, inputs, fiducials, robot_base
        As the loaded `Case`'s.
    gravity, robot_base_info
        As the loaded `Case`'s.
    notes : tuple of str
        The loaded case's notes and those of the checks.
    calibration : tuple of dict
        Per structure: the simulated mean tip error against the budget's calibrated range.
    dicom_series : Path or None
        The CT's DICOM series, when margins.seg.dcm can refer to its instances.
    """

    @classmethod
    def of(cls, case: Case, **checked: Any) -> PreparedCase:
        """The loaded `case` with what the checks found (`notes`, `calibration`, `dicom_series`)."""
        values: dict[str, Any] = {f.name: getattr(case, f.name) for f in fields(Case)}
        return cls(**(values | checked))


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


def read_labels(path: Path, ct_grid: Grid, source: str, notes: list[str], wanted: set | None = None,
                ct_frame_of_reference: str = ""):
    """(the label map on the CT's grid, the DICOM SEG's segments or None) of the case's `labels`:
    a label image, or a DICOM SEG (margins.io.dicomseg_reader; only the `wanted` segments, by number or
    label) placed exactly on the CT's grid, its segment numbers the label map's values (the lowest
    number where segments overlap; each segment keeps its own mask)."""
    from margins.core.geometry import embed_on_grid
    from margins.io.dicomseg_reader import SegLabels, is_dicom_seg, read_seg
    if is_dicom_seg(path):
        grid, arrays, names = read_seg(path, source, "labels", wanted, ct_frame_of_reference)
        masks = {}
        for n, a in arrays.items():
            m = embed_on_grid(a, grid, ct_grid)
            if m is None:
                raise InputError(source, f"DICOM SEG {path} is not on the CT's physical grid.\n  CT:  "
                                         f"{ct_grid.describe()}\n  SEG: {grid.describe()}", "labels")
            masks[n] = m
        label_map = np.zeros(ct_grid.size, dtype=np.uint16)
        for n in sorted(masks, reverse=True):            # the lowest number wins where segments overlap
            label_map[masks[n]] = n
        return label_map, SegLabels(masks, names, Path(path))
    arr, grid = read_image(path, "label map", f"{source}: labels")
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise InputError(source, f"label map {path} holds non-integer values", "labels")
    return _on_ct_grid(arr, grid, ct_grid, "label map", source, "labels", notes), None


def _wanted_segments(spec) -> set:
    """The label values and segment labels a case names (a DICOM SEG reads only those)."""
    items = list(spec.structures) + ([spec.target] if spec.target is not None else [])
    out = {v for it in items for v in (it.label, it.segment) if v is not None}
    fid = getattr(spec.placement, "fiducials", None) if spec.placement is not None else None
    label = getattr(fid, "label", None)
    if label is not None:
        out.add(label)
    return out


def read_on_grid(fpath: Path, ct_grid: Grid, what: str, source: str, field: str, notes: list[str]) -> np.ndarray:
    """An image file's array on the CT's grid (reordered exactly if stored with permuted or flipped
    axes); InputError naming `field` when it lies elsewhere."""
    arr, grid = read_image(fpath, what, f"{source}: {field}")
    return _on_ct_grid(arr, grid, ct_grid, what, source, field, notes)


def read_mask(fpath: Path, ct_grid: Grid, what: str, source: str, field: str, notes: list[str]) -> np.ndarray:
    """A 0/1 (non-zero) mask file on the CT's grid; InputError naming `field` when it is off the
    grid or empty."""
    m = read_on_grid(fpath, ct_grid, f"{what} mask", source, field, notes) != 0
    if not m.any():
        raise InputError(source, f"mask {fpath} is empty (no non-zero voxel)", field)
    return m


def _default_output(spec: CaseSpec, path: Path) -> Path:
    return _resolve(path.parent, spec.output) if spec.output else path.parent / "out" / (spec.name or path.stem)


def case_spec(path: Path) -> CaseSpec:
    """The validated case file alone (no image read)."""
    path = Path(path)
    return validate(CaseSpec, load_yaml(path, "case file"), str(path))


def case_output(path: Path) -> Path:
    """The case's own output folder, from its file alone (no image read): for commands whose
    default output sits beside it (`<case output>-verify`, `-trajectory`)."""
    return _default_output(case_spec(path), Path(path))


def beside_output(output: Path, what: str) -> Path:
    """The folder of a command that writes beside a case's own output folder: `<output>-<what>`
    (`-verify`, `-trajectory`, `-sensitivity`)."""
    output = Path(output)
    return output.with_name(f"{output.name}-{what}")


@dataclass
class VoxelSets:
    """Where a case's voxel sets (structures, target) come from: a label of the label map, a
    segment of a DICOM SEG, or a mask file of their own. Messages name the case file's field."""

    src: str                         # the case file, as messages name it
    base: Path                       # its folder (relative paths)
    grid: Grid                       # the CT's
    labels: np.ndarray | None        # the label map on the CT's grid
    seg: SegLabels | None            # the DICOM SEG's segments
    inputs: dict                     # every file read, by role (a mask file joins it)
    notes: list[str]

    def mask(self, item, where: str, what: str, named: str | None = None) -> np.ndarray:
        """The item's mask; messages name the field as `where` (with the structure's name: `named`)."""
        said = f"{where} ({named})" if named else where
        if item.segment is not None:
            if self.seg is None:
                raise InputError(self.src, "a 'segment' needs a DICOM SEG as the case's 'labels'", f"{said}.segment")
            if item.segment not in self.seg.labels:
                raise InputError(self.src, f"segment '{item.segment}' is not in the DICOM SEG {self.seg.path} "
                                           f"(segments: {', '.join(self.seg.present())})", f"{said}.segment")
            numbers = self.seg.labels[item.segment]
            if len(numbers) > 1:
                raise InputError(self.src, f"segment label '{item.segment}' names segments {numbers} of the DICOM "
                                           f"SEG {self.seg.path}: give the one meant as label: N", f"{said}.segment")
            if not self.seg.masks[numbers[0]].any():
                raise InputError(self.src, f"segment '{item.segment}' of the DICOM SEG {self.seg.path} is empty",
                                 f"{said}.segment")
            return self.seg.masks[numbers[0]]
        if item.label is not None and self.seg is not None:
            if item.label not in self.seg.masks:           # (every wanted segment is read: it has none)
                raise InputError(self.src, f"segment {item.label} is not in the DICOM SEG {self.seg.path} "
                                           f"(segments: {', '.join(self.seg.present())})", f"{said}.label")
            if not self.seg.masks[item.label].any():
                raise InputError(self.src, f"segment {item.label} of the DICOM SEG {self.seg.path} is empty",
                                 f"{said}.label")
            return self.seg.masks[item.label]
        if item.label is not None:
            if self.labels is None:
                raise InputError(self.src, "a 'label' needs the case's 'labels' map", f"{said}.label")
            m = self.labels == item.label
            if not m.any():
                present = [int(v) for v in np.unique(self.labels) if v != 0][:30]
                raise InputError(self.src, f"label {item.label} does not occur in the label map "
                                           f"(present: {present})", f"{said}.label")
            return m
        fpath = _resolve(self.base, item.file)
        self.inputs[f"{where}.file"] = fpath
        return read_mask(fpath, self.grid, what, self.src, f"{said}.file", self.notes)


def load_case(path: Path, output: Path | None = None, overrides: dict | None = None) -> Case:
    """Validate the case file and everything it names, and load its images. Writes nothing.

    Parameters
    ----------
    path : Path
        The case file (YAML).
    output : Path, optional
        The output folder; default: the case file's `output:`, else `out/<case name>` beside it.
    overrides : dict, optional
        Simulation settings given on the command line (``{'trials': 5000, 'seed': None}``; None
        means not given), validated like the file's (`Settings.merged`).

    Returns
    -------
    Case
        The loaded case: images on the CT's grid, structures, budget and settings.

    Raises
    ------
    InputError
        Anything wrong in the file or what it names (file, field and what is wrong)."""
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

    labels, seg = None, None
    if spec.labels is not None:
        labels_path = _resolve(base, spec.labels)
        inputs["labels"] = labels_path
        from margins.io.dicomseg_reader import frame_of_reference
        labels, seg = read_labels(labels_path, ct_grid, src, notes, _wanted_segments(spec),
                                  frame_of_reference(image_path) if image_path.is_dir() else "")

    sets = VoxelSets(src, base, ct_grid, labels, seg, inputs, notes)

    structures = []
    used = {s.label for s in spec.structures if s.label is not None}
    next_label = max(used, default=0) + 1
    for i, s in enumerate(spec.structures):
        m = sets.mask(s, f"structures[{i}]", f"structure '{s.name}'", s.name)
        if s.label is not None:
            lab = s.label
        else:
            lab, next_label = next_label, next_label + 1
        levels = s.levels()
        structures.append(Structure(s.name, i, lab, levels, m, list(s.penalty_weights or [1.0] * len(levels))))

    target = sets.mask(spec.target, "target", "target") if spec.target is not None else None
    if target is not None:
        notes += target_overlap(target, structures, ct_grid, src)

    fiducials, fiducials_from = placement_fiducials(spec.placement, base, labels, ct_grid, src, inputs)
    robot_base, robot_base_from, robot_base_info = placement_robot_base(spec.placement, src, ct, ct_grid, target,
                                                                         structures)
    gravity, gravity_from = placement_gravity(spec.placement, src)
    budget = load_budget(spec.errors, path, SourceContext(grid=ct_grid, image=ct, base_dir=base, fiducials=fiducials,
                                                          fiducials_from=fiducials_from, robot_base=robot_base,
                                                          robot_base_from=robot_base_from, gravity=gravity,
                                                          gravity_from=gravity_from))
    if gravity is not None and not any(getattr(s, "has_weight", False) for s in budget.sources):
        notes.append(f"{src}: placement.gravity_direction: no source of the budget uses it (no robot weight)")
    if isinstance(spec.errors, str):
        inputs["errors"] = Path(budget.source_file)
    for i, source in enumerate(budget.sources):
        for k, f in enumerate(source.input_files):
            inputs[f"errors.sources[{i}].file{k + 1}"] = Path(f)

    settings = spec.simulation.merged(src, **(overrides or {}))
    for structure in structures:
        level = structure.strictest
        if not settings.certifiable(level):
            raise InputError(src, f"{settings.validation_count(level)} validation trials can never certify "
                                  f"{level} (even with no failure; at least "
                                  f"{trials_to_certify(level, settings.confidence)} are needed)",
                             "simulation.validation_trials")
    if min(ct_grid.size) < 2:
        raise InputError(src, f"the CT must be 3-D with at least 2 voxels along every axis (size {ct_grid.size})",
                         "image")
    if settings.region == "target" and target is None:
        raise InputError(src, "region 'target' needs a 'target' in the case", "simulation.region")
    name = spec.name or path.stem
    out = output if output is not None else _default_output(spec, path)
    return Case(path, spec, name, ct_grid, ct, structures, target, budget, settings, Path(out), tuple(notes), inputs,
                fiducials, robot_base, gravity, robot_base_info)
