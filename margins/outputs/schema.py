"""The contract of `report.json` (and of `verify.json`, `trajectory.json`): pydantic models of every
field `margin plan` (`verify`, `trajectory`) writes, the version scripts can rely on, and the JSON
Schema generated from them (shipped beside this module as `schemas/<kind>.schema.json`, and shown
in the docs).

`build_report` validates every report against `PlanReport` before anything is written, so a field
the code adds, drops or retypes without changing these models fails at once; a change of the
models without a new `SCHEMA_VERSION` fails a test (the committed schema would differ). Unknown
keys are refused (`extra="forbid"`) so the schema says everything a report can hold.

Versioning: the minor number grows when fields are added (scripts that read fields keep working;
a validator of the older schema refuses the new field, so validate a file against the schema of
its own `schema_version`), the major number when a field is removed, renamed or changes its
meaning or type. History: 1.1 added `created_utc` to report.json; 1.2 added the provenance
(`version`, `error_budget`, `inputs`, `libraries`, `runtime_s`, `created_utc`) to verify.json and
trajectory.json.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_VERSION = "1.2"
SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Validation(_Strict):
    """The independent estimate of one certification round (trials no decision has seen)."""

    trials: int
    preserved: int = Field(description="trials in which the structure stays intact")
    estimate: float
    lower_bound: float = Field(description="one-sided Clopper-Pearson lower bound at `confidence`")
    confidence: float = Field(description="1 - alpha / 2^round: every round's figure holds at the case's confidence")
    certified: bool
    round: int


class InSample(_Strict):
    rank_stream: float | None
    stop_stream: float | None
    trials: int
    rank_trials: int | None = Field(description="the prefix of the rank stream used for ranking (None: all)")


class Thickness(_Strict):
    """mm: the distance to the structure of the drillable voxels that bound the margin."""

    min: float
    median: float
    max: float


class SourceRow(_Strict):
    """One error source (or a named part of it, or the total) at the structure's centre."""

    name: str
    type: str
    coupling: str
    rms_mm: float
    mean_mm: float
    principal_std_mm: list[float]
    principal_axes: list[list[float]]
    anisotropy: float
    share_first_two: float
    share: float | None = Field(default=None, description="this row's share of the total mean square error")


class Calibration(_Strict):
    structure: str
    mean_error_mm: float | None = Field(description="None: not evaluable (outside the robot's workspace)")
    range_mm: list[float]
    within: bool


class UniformEqualVolume(_Strict):
    thickness_mm: float
    voxels: int
    estimate: float
    lower_bound: float
    reaches: bool


class UniformSamePreservation(_Strict):
    thickness_mm: float
    voxels: int
    volume_mm3: float
    estimate: float
    lower_bound: float
    target_removed_beyond_ours_voxels: int
    target_removed_beyond_ours_mm3: float


class UniformMargin(_Strict):
    """The variable margin against uniform ones, on the trials of its last certification round."""

    def variable_margin_mm3(self, structure: StructureReport) -> float:
        """The variable margin's volume as the comparison counts it: as grown, with the voxels of
        other structures it reaches, as the uniform margins it is compared with count theirs
        (margin_<name>.nii.gz and `margin_volume_mm3` leave those out)."""
        return self.variable_margin_voxels * structure.structure_volume_mm3 / structure.structure_voxels

    level: float
    trials: int
    confidence: float
    step_mm: float
    variable_margin_voxels: int
    curve: list[tuple[float, int]] = Field(description="[uniform thickness mm, trials preserved], mm descending")
    equal_volume: UniformEqualVolume
    same_preservation: UniformSamePreservation | None = Field(
        description="the thinnest uniform margin that certifies the same level; None: none within the error reach")


class Certification(_Strict):
    round: int
    estimate: float
    lower_bound: float
    confidence: float
    band_voxels: int


class Iteration(_Strict):
    iteration: int
    level: int = Field(description="index of the nested level being grown (0 = inner)")
    margin_voxels: int
    shell_voxels: int
    preservation_stop: float | None = None
    stop_trials: int | None = None
    certification: Certification | None = None


class Level(_Strict):
    """One nested level of a structure (`preservation: [0.9, 0.99]`); one not grown has four fields."""

    level: int
    grown: bool
    preservation_target: float
    preservation_estimate: float | None = None
    validation: Validation | None = None
    certified: bool
    certification_rounds: int | None = None
    margin_voxels: int | None = None
    margin_volume_mm3: float | None = None
    thickness_mm: Thickness | None = None
    iterations: int | None = None
    converged: bool | None = None
    stop_reason: str | None = None


class Penalty(_Strict):
    weights: list[float]
    eta: float | None
    definition: str
    levels_not_grown: list[int]


class StructureReport(_Strict):
    """One structure's margin and its figures."""

    name: str
    label: int | None = Field(description="its value in margins.nii.gz")
    preservation_target: float = Field(description="the strictest wanted preservation of the structure")
    method: Literal["monte_carlo", "analytic"]
    preservation_estimate: float | None = Field(description="the stopping stream's estimate (decided on; not certified)")
    in_sample: InSample
    validation: Validation | None = Field(description="the last certification round: the certified figure")
    certified: bool
    certification_rounds: int
    structure_voxels: int
    structure_volume_mm3: float
    margin_voxels: int = Field(description="voxels of margin_<name>.nii.gz")
    margin_volume_mm3: float
    thickness_mm: Thickness = Field(description="over the final shell's voxels")
    thickness_map_mm: Thickness = Field(description="over the margin's voxels (thickness_<name>.nii.gz)")
    target_overlap_voxels: int = Field(description="target voxels inside the structure or its margin (kept from the drill)")
    target_overlap_mm3: float
    iterations: int
    converged: bool
    stop_reason: str = Field(description="certified, region_exhausted, max_iterations or stop_estimate_reached_target")
    region: Literal["structure", "target"] = Field(description="where the drill may target: around the structure or the target")
    reach_mm: float = Field(description="the largest plausible error reach around the structure (sizes its crop)")
    shell_voxels: int
    error_sources: list[SourceRow] = Field(description="each source and the total at the structure's centre")
    calibration: Calibration | None = Field(description="the budget's calibration check; None without one")
    uniform_margin: UniformMargin | None = Field(description="the comparison with uniform margins; None when off")
    extruded_faces: list[str] = Field(description="image faces the structure touches (taken to continue beyond)")
    history: list[Iteration] = Field(description="one row per growth iteration")
    levels: list[Level] | None = Field(default=None, description="nested levels only: one per level")
    shown_level: float | None = Field(default=None, description="the level the structure's summary figures are of")
    penalty: Penalty | None = Field(default=None, description="nested levels only: Haidegger's penalty")


class ReportSettings(_Strict):
    """The case's `simulation:` block as it ran (trials, seed: top level; method: per structure)."""

    validation_trials: int | None
    add_fraction: float
    max_iterations: int
    connectivity: Literal[6, 18, 26]
    burr_radius_mm: float
    certify: bool
    region: Literal["structure", "target"]
    confidence: float
    compare_uniform: bool
    adaptive_ranking: bool
    layered_growth: bool


class GridReport(_Strict):
    """The CT's grid in SimpleITK's LPS frame; every output lies on it."""

    size: list[int]
    spacing_mm: list[float]
    origin_mm: list[float]
    direction: list[float] = Field(description="9 values, row-major, as SimpleITK's GetDirection()")


class BudgetSource(_Strict):
    name: str
    type: str
    coupling: str
    detail: str


class ErrorBudget(_Strict):
    file: str
    sources: list[BudgetSource]


class InputFile(_Strict):
    path: str
    sha256: str


class TargetReport(_Strict):
    voxels_before: int
    voxels_after: int
    removed_voxels: int
    removed_mm3: float


class PlanReport(_Strict):
    """`report.json`: the plan of one case."""

    schema_version: str = Field(description="MAJOR.MINOR of this schema (margins.outputs.schema)")
    case: str = Field(description="the case's name (its output folder's)")
    version: str = Field(description="the margin package's version")
    seed: int = Field(description="the seed of every random stream: the same seed gives bit-identical margins")
    trials: int = Field(description="trials per decision stream (ranking and stopping)")
    settings: ReportSettings
    all_reached: bool = Field(description="every structure certified its wanted preservation (exit 0, else 3)")
    structures: list[StructureReport]
    grid: GridReport
    error_budget: ErrorBudget
    notes: list[str] = Field(description="what loading, the checks and planning found worth saying")
    inputs: dict[str, InputFile] = Field(description="every file the plan read, by role, with its content hash")
    libraries: dict[str, str | None] = Field(description="python and the libraries' versions (None: not installed)")
    runtime_s: float = Field(description="seconds of planning (differs run to run)")
    created_utc: str = Field(description="when the plan was written, ISO 8601 UTC (differs run to run; since 1.1)")
    target: TargetReport | None = Field(default=None, description="the target before and after the margins; absent without one")

    @property
    def nothing_to_drill(self) -> bool:
        """The case has a target and the structures and margins cover all of it."""
        return self.target is not None and self.target.voxels_after == 0

    @property
    def success(self) -> bool:
        """What `margin plan` exits 0 for: every structure certified and something left to drill."""
        return self.all_reached and not self.nothing_to_drill


# -- verify.json and trajectory.json: the checks of a plan or a drill path made elsewhere ---------


class _Preservation(_Strict):
    """One structure's preservation figures on the `verify` stream (a structure the plan or the
    tunnel enters: 0 preserved, not passed, no voxel evaluated)."""

    name: str
    preservation_target: float = Field(description="the strictest wanted preservation of the structure")
    trials: int
    preserved: int
    estimate: float
    lower_bound: float = Field(description="one-sided Clopper-Pearson lower bound at `confidence`")
    passed: bool = Field(description="the lower bound reaches the wanted preservation")
    evaluated_voxels: int = Field(description="plan voxels within the error reach of the structure (drilled in every trial)")


class VerifiedStructure(_Preservation):
    plan_voxels_inside: int = Field(description="plan voxels inside the structure (then nothing else is evaluated)")
    closest_mm: float = Field(description="the plan's closest voxel centre to the structure's (0 when inside)")
    confidence: float
    max_voxel_risk: float = Field(description="the largest share of trials one plan voxel alone damages the structure in")


class _Provenance(_Strict):
    """Where a check's figures come from, as report.json says it of a plan (since 1.2). A report
    lists these after its own fields: `class VerifyReport(_Provenance, _VerifyFields)` (pydantic
    orders fields from the last base to the first)."""

    version: str = Field(description="the margin package's version")
    error_budget: ErrorBudget
    inputs: dict[str, InputFile] = Field(description="every file the check read, by role, with its content hash")
    libraries: dict[str, str | None] = Field(description="python and the libraries' versions (None: not installed)")
    runtime_s: float = Field(description="seconds from reading the case to writing the outputs (differs run to run)")
    created_utc: str = Field(description="when the outputs were written, ISO 8601 UTC (differs run to run)")


class _VerifyFields(_Strict):
    schema_version: str = Field(description="MAJOR.MINOR of this schema (margins.outputs.schema)")
    case: str
    plan: str = Field(description="where the plan came from: a mask file, a label of the label map or a uniform margin")
    plan_voxels: int
    plan_volume_mm3: float
    seed: int
    stream: str = Field(description="the random stream the figures are drawn on")
    structures: list[VerifiedStructure]
    all_passed: bool = Field(description="every structure passed (exit 0, else 3)")
    notes: list[str]
    output: str = Field(description="the folder verify.json and the risk maps are in")


class VerifyReport(_Provenance, _VerifyFields):
    """`verify.json`: a plan made elsewhere, checked against every structure of the case."""


class TunnelStructure(_Preservation):
    confidence: float
    tunnel_voxels_inside: int = Field(description="the structure's voxels within the drill's radius of the path")
    shaft_voxels_inside: int = Field(description="the structure's voxels the drill's line meets beyond the entry")
    wall_clearance_mm: float = Field(description="the tunnel wall's smallest distance to the structure's voxel centres")
    max_voxel_risk: float | None = Field(default=None, description="the certified trajectory only: the largest "
                                         "share of trials one tunnel voxel alone damages the structure in")


class TunnelCheck(_Strict):
    """One straight path entry -> target against every structure, on one stream."""

    entry_mm: list[float] = Field(description="LPS mm")
    target_mm: list[float] = Field(description="LPS mm")
    length_mm: float
    stream: str
    risk_share: float = Field(description="the worst structure's (1 - lower bound) / (1 - wanted): <= 1 passes")
    all_passed: bool
    worst_structure: str | None
    min_clearance_mm: float | None
    structures: list[TunnelStructure]
    candidate: int | None = Field(default=None, description="with --search: the entry's index (0: the given entry)")
    given_entry: bool | None = Field(default=None, description="with --search: the entry given on the command line")
    rank_estimate_share: float | None = Field(default=None, description="a finalist's risk share on the rank stream's estimates")
    rank: int | None = Field(default=None, description="with --search: the place among the finalists (1: chosen)")


class RankedEntry(_Strict):
    candidate: int
    entry_mm: list[float]
    given_entry: bool
    estimate_share: float
    min_clearance_mm: float | None
    estimates: dict[str, float] = Field(description="each structure's estimate on the rank stream")


class TrajectorySearch(_Strict):
    """How the entry was chosen (--search): every candidate ranked, the finalists compared."""

    radius_mm: float
    step_mm: float
    bone_hu: float
    candidates: int
    surface_candidates: int
    rank_stream: str
    rank_trials: int
    select_stream: str
    finalists: int
    finalists_ranked: list[TunnelCheck]
    ranking: list[RankedEntry]


class _TrajectoryFields(_Strict):
    schema_version: str = Field(description="MAJOR.MINOR of this schema (margins.outputs.schema)")
    case: str
    diameter_mm: float
    seed: int
    stream: str = Field(description="the random stream of the certification")
    search: TrajectorySearch | None = Field(default=None, description="absent without --search")
    trajectory: TunnelCheck = Field(description="the certified path")
    tunnel_voxels: int
    tunnel_volume_mm3: float
    all_passed: bool = Field(description="the path preserves every structure (exit 0, else 3)")
    notes: list[str]
    output: str


class TrajectoryReport(_Provenance, _TrajectoryFields):
    """`trajectory.json`: a straight drill path (or the search's choice) certified."""


MODELS: dict[str, type[BaseModel]] = {"report": PlanReport, "verify": VerifyReport, "trajectory": TrajectoryReport}


def dumped(model: BaseModel) -> str:
    """An output file's JSON text: the fields as built (a field left out stays out), in the models' order."""
    return json.dumps(model.model_dump(mode="json", exclude_unset=True), indent=2) + "\n"


def json_schema(kind: str = "report") -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one output file, generated from its model."""
    schema = MODELS[kind].model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = f"margin {kind}.json, schema {SCHEMA_VERSION}"
    return schema


def _canonical(node: Any) -> Any:
    """The schema with every `required` list sorted: the contract, not the models' field order."""
    if isinstance(node, dict):
        return {k: sorted(v) if k == "required" and isinstance(v, list) else _canonical(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_canonical(v) for v in node]
    return node


def schema_text(kind: str = "report") -> str:
    """The schema as the committed file holds it (sorted keys and required lists, so a diff shows
    what changed and the order the models list their fields in changes nothing)."""
    return json.dumps(_canonical(json_schema(kind)), indent=2, sort_keys=True) + "\n"


def schema_digest(kind: str = "report") -> str:
    import hashlib
    return hashlib.sha256(schema_text(kind).encode()).hexdigest()


def write_schemas(folder: Path = SCHEMA_DIR) -> list[Path]:
    """Regenerate the shipped schema files (after a change of the models and of SCHEMA_VERSION)."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for kind in MODELS:
        path = folder / f"{kind}.schema.json"
        path.write_text(schema_text(kind))
        out.append(path)
    return out


if __name__ == "__main__":          # python -m margins.outputs.schema
    for p in write_schemas():
        print(f"{p} ({schema_digest(p.name.split('.')[0])})")
