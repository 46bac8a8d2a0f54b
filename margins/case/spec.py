"""The case file's schema: what `margin plan CASE.yaml` may say, validated by pydantic.

Unknown keys are errors; the messages name the file and the field path (`margins.case.schema`).
The `simulation:` block is `margins.case.settings.Settings`, the engine's settings themselves.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .schema import FieldError
from .settings import Settings

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


Probability = Annotated[float, Field(gt=0.0, lt=1.0)]


class VoxelSet(_Strict):
    """A set of voxels: a value of the case's label map (with a DICOM SEG as `labels`: a segment
    number), a segment of that SEG by its label (`segment`), or a 0/1 mask file on the CT grid."""

    label: int | None = Field(default=None, ge=1)
    segment: str | None = Field(default=None, min_length=1)
    file: str | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if sum(v is not None for v in (self.label, self.segment, self.file)) != 1:
            raise ValueError("give exactly one of 'label' (a value of the label map, or a DICOM SEG's segment "
                             "number), 'segment' (a DICOM SEG's segment label) or 'file' (a 0/1 mask)")
        return self


class StructureSpec(VoxelSet):
    name: str
    preservation: Probability | list[Probability]   # one level, or nested levels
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

    def levels(self) -> list[float]:
        """The wanted preservation as nested levels, ascending (one number is a list of one)."""
        return list(self.preservation) if isinstance(self.preservation, list) else [self.preservation]

    @model_validator(mode="after")
    def _weights(self):
        n = len(self.levels())
        if self.penalty_weights is not None and len(self.penalty_weights) != n:
            raise FieldError(("penalty_weights",), f"give one weight per preservation level ({n})")
        return self

    @field_validator("name")
    @classmethod
    def _name(cls, v):
        if not NAME_RE.match(v):
            raise ValueError("use letters, digits, '_', '-' or '.' (it names output files)")
        return v


class TargetSpec(VoxelSet):
    """The bone volume planned for removal."""


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class LabelFiducials(_Strict):
    """Fiducials segmented in the label map: each connected piece of `label` is one fiducial."""

    label: int = Field(ge=1)
    count: int | None = Field(default=None, ge=3)
    min_voxels: int = Field(default=1, ge=1)


class RobotBaseSpec(_Strict):
    """The robot base frame in image space (LPS mm): either its origin and x, y, z axes (or a
    rotation vector in degrees; neither: the image axes), or derived from the anatomy: the bone
    surface nearest an anchor (`target`'s centroid, a structure's name, or a point), its outward
    normal as base z, the origin `standoff_mm` out along it (margins.core.bone_surface)."""

    origin_mm: Vec3 | None = None
    axes: Annotated[list[Vec3], Field(min_length=3, max_length=3)] | None = None
    rotation_deg: Vec3 | None = None
    anchor: str | Vec3 | None = None
    standoff_mm: float | None = Field(default=None, gt=0)
    bone_hu: float = 300.0
    normal_radius_mm: float = Field(default=10.0, gt=0)
    search_mm: float = Field(default=60.0, gt=0)
    outward: Vec3 | None = None
    normal_from: Literal["surface", "outward"] = "surface"
    x_axis: Vec3 | None = None

    @model_validator(mode="after")
    def _one_form(self):
        if self.axes is not None and self.rotation_deg is not None:
            raise ValueError("give axes or rotation_deg, not both")
        if (self.origin_mm is None) == (self.anchor is None):
            raise ValueError("give origin_mm (with axes or rotation_deg) or anchor (with standoff_mm), one of them")
        if self.anchor is not None:
            if self.axes is not None or self.rotation_deg is not None:
                raise ValueError("an anchored base takes its axes from the bone surface: drop axes / rotation_deg "
                                 "(x_axis orients it)")
            if self.standoff_mm is None:
                raise ValueError("an anchored base needs standoff_mm (the base origin's distance from the bone)")
            if self.normal_from == "outward" and self.outward is None:
                raise ValueError("normal_from: outward needs `outward` (the direction out of the bone)")
        elif any(v is not None for v in (self.standoff_mm, self.outward, self.x_axis)) or \
                bool({"bone_hu", "normal_radius_mm", "search_mm", "normal_from"} & self.model_fields_set):
            raise ValueError("standoff_mm, bone_hu, normal_radius_mm, search_mm, outward, normal_from and x_axis "
                             "belong to an anchored base (anchor: ...)")
        return self


class PlacementSpec(_Strict):
    """Where the system sits on this patient (README, "The case file"); the budget's sources read it."""

    fiducials: str | LabelFiducials | list[Vec3] | None = None
    robot_base: RobotBaseSpec | None = None
    gravity_direction: Vec3 | None = None      # image space (LPS): how the patient lies on the table

    @field_validator("gravity_direction")
    @classmethod
    def _unit(cls, v):
        if v is not None and (not all(math.isfinite(x) for x in v) or math.hypot(*v) < 1e-9):
            raise ValueError("gravity_direction must be a finite, non-zero vector (image space, LPS)")
        return v

    @field_validator("fiducials")
    @classmethod
    def _finite(cls, v):
        if isinstance(v, list) and len(v) < 3:
            raise ValueError("at least 3 fiducials are needed for a registration")
        if isinstance(v, list) and not all(math.isfinite(x) for p in v for x in p):
            raise ValueError("fiducials must be finite numbers (mm)")
        if isinstance(v, str) and not v.strip():
            raise ValueError("fiducials: give a point file, a list of [x, y, z] or {label: N}")
        return v


class CaseSpec(_Strict):
    name: str | None = None
    image: str
    labels: str | None = None
    structures: list[StructureSpec] = Field(min_length=1)
    target: TargetSpec | None = None
    placement: PlacementSpec | None = None
    errors: str | dict
    simulation: Settings = Field(default_factory=Settings)
    output: str | None = None
    segment_codes: str | None = Field(default=None, min_length=1)   # margins.case.segment_codes: the case's own table

    @model_validator(mode="after")
    def _unique_names(self):
        seen = set()
        for i, s in enumerate(self.structures):
            if s.name in seen:
                raise FieldError(("structures", i, "name"), f"structure name '{s.name}' is used twice")
            seen.add(s.name)
        return self
