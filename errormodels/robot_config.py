"""The `robot` source's budget block, validated: joints, redundancy rule, density-scaled force,
and the skull attachment (frame sections, beams, bone screws). See `errormodels.robot` for the
block's full example and the model."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator, model_validator

from .attachment import Attachment, Beam, Screw, Section
from .base import SourceConfig
from .kinematics import RedundancyRule
from .rotations import rotvec_to_matrix

Vec3 = tuple[float, float, float]
ScalarOrVec3 = float | Vec3
DEG = math.pi / 180.0


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _nonneg(v, key):
    arr = np.broadcast_to(np.asarray(v, dtype=float), (3,)) if v is not None else np.zeros(3)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{key} must be finite and >= 0")
    return v


class JointConfig(_Strict):
    name: str | None = None
    type: Literal["prismatic", "revolute"]
    axis: Vec3
    origin_mm: Vec3 = (0.0, 0.0, 0.0)
    limits: tuple[float, float] | None = None  # mm | deg
    backlash: float = 0.0  # +-b, mm | deg
    homing_std: float = 0.0  # mm | deg
    encoder_resolution: float = 0.0  # one count, mm | deg (error uniform +-res/2)
    stiffness: float | None = None  # along/about the motion; None = rigid
    virtual_stiffness: None | float | list[float | None] = None  # prismatic: 3 values, revolute: 1
    origin_calibration_std_mm: ScalarOrVec3 = 0.0
    axis_calibration_std_rad: ScalarOrVec3 = 0.0

    @field_validator("backlash", "homing_std", "encoder_resolution")
    @classmethod
    def _nn(cls, v, info):
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"{info.field_name} must be finite and >= 0")
        return v

    @field_validator("origin_calibration_std_mm", "axis_calibration_std_rad")
    @classmethod
    def _nn3(cls, v, info):
        return _nonneg(v, info.field_name)

    @field_validator("stiffness")
    @classmethod
    def _k(cls, v):
        if v is not None and not v > 0:
            raise ValueError("stiffness must be > 0 (omit it for a rigid joint)")
        return v

    @model_validator(mode="after")
    def _check(self):
        want = 3 if self.type == "prismatic" else 1
        vs = self.virtual_stiffness
        if isinstance(vs, list):
            if len(vs) != want:
                raise ValueError(f"virtual_stiffness of a {self.type} joint needs {want} value(s) "
                                 f"(prismatic: about its x, y, z; revolute: about u_phi), got {len(vs)}")
            if any(k is not None and not k > 0 for k in vs):
                raise ValueError("virtual_stiffness values must be > 0 (null = rigid)")
        elif vs is not None:
            if not vs > 0:
                raise ValueError("virtual_stiffness must be > 0")
        if self.limits is not None and self.limits[0] > self.limits[1]:
            raise ValueError("limits must be [low, high]")
        if np.linalg.norm(self.axis) < 1e-12:
            raise ValueError("axis must be a non-zero vector")
        return self

    @property
    def unit(self) -> float:
        """Config unit -> internal unit (mm or rad)."""
        return 1.0 if self.type == "prismatic" else DEG

    def virtual_list(self) -> list[float]:
        want = 3 if self.type == "prismatic" else 1
        vs = self.virtual_stiffness
        vals = vs if isinstance(vs, list) else [vs] * want
        return [math.inf if v is None else float(v) for v in vals]


class RedundancyConfig(_Strict):
    rule: Literal["fixed", "spindle_direction", "aim_from_point"] = "fixed"
    angle_deg: float | list[float] = 0.0  # 'fixed' (and fallback of the other rules)
    direction: Vec3 | None = None  # 'spindle_direction', image space
    point_mm: Vec3 | None = None  # 'aim_from_point', image space

    @model_validator(mode="after")
    def _check(self):
        if self.rule == "spindle_direction" and self.direction is None:
            raise ValueError("rule 'spindle_direction' needs `direction`")
        if self.rule == "aim_from_point" and self.point_mm is None:
            raise ValueError("rule 'aim_from_point' needs `point_mm`")
        return self

    def build(self) -> RedundancyRule:
        ang = self.angle_deg if isinstance(self.angle_deg, list) else [self.angle_deg]
        return RedundancyRule(self.rule, tuple(a * DEG for a in ang),
                              None if self.direction is None else np.asarray(self.direction, float),
                              None if self.point_mm is None else np.asarray(self.point_mm, float))


class DensityConfig(_Strict):
    """Force factor from CT density: factor = f0 + (f1 - f0) clip((HU - h0) / (h1 - h0), 0, 1),
    HU the mean over the (2 radius_vox + 1)^3 voxels around the target's nearest voxel."""

    hu: tuple[float, float]
    factor: tuple[float, float]
    radius_vox: int = 1

    @model_validator(mode="after")
    def _check(self):
        if not self.hu[1] > self.hu[0]:
            raise ValueError("force_from_density.hu must be [low, high] with high > low")
        if min(self.factor) < 0:
            raise ValueError("force_from_density.factor must be >= 0")
        if self.radius_vox < 0:
            raise ValueError("force_from_density.radius_vox must be >= 0")
        return self


class SectionConfig(_Strict):
    """Either explicit properties or a shape (explicit values override the shape's)."""

    E_mpa: float
    G_mpa: float | None = None  # default E / (2 (1 + 0.33))
    rect_mm: tuple[float, float] | None = None  # width along local y, height along local z
    round_mm: float | None = None  # solid round, diameter
    tube_mm: tuple[float, float] | None = None  # outer, inner diameter
    A_mm2: float | None = None
    Iy_mm4: float | None = None
    Iz_mm4: float | None = None
    J_mm4: float | None = None

    def build(self) -> Section:
        E = self.E_mpa
        G = self.G_mpa if self.G_mpa is not None else E / (2 * 1.33)
        if self.rect_mm is not None:
            base = Section.rectangle(E, G, *self.rect_mm)
        elif self.round_mm is not None:
            base = Section.round(E, G, self.round_mm)
        elif self.tube_mm is not None:
            base = Section.tube(E, G, *self.tube_mm)
        else:
            base = None
        vals = {}
        for key, attr in (("A_mm2", "A"), ("Iy_mm4", "Iy"), ("Iz_mm4", "Iz"), ("J_mm4", "J")):
            v = getattr(self, key)
            if v is None:
                if base is None:
                    raise ValueError(f"section needs {key} (or a shape: rect_mm / round_mm / tube_mm)")
                v = getattr(base, attr)
            if not v > 0:
                raise ValueError(f"section {key} must be > 0")
            vals[attr] = v
        return Section(E, G, **vals)


class BeamConfig(_Strict):
    nodes: tuple[int, int]
    section: str
    y_ref: Vec3 | None = None  # reference for the local y axis


class ScrewPropsConfig(_Strict):
    free_length_mm: float
    diameter_mm: float
    E_mpa: float
    axial_stiffness_n_per_mm: float          # screw-bone interface, along the screw
    lateral_stiffness_n_per_mm: float        # across the screw
    bending_stiffness_nmm_per_rad: float     # tilt of the screw in the bone
    torsional_stiffness_nmm_per_rad: float   # about the screw axis

    @model_validator(mode="after")
    def _check(self):
        for k in ("free_length_mm", "diameter_mm", "E_mpa", "axial_stiffness_n_per_mm",
                  "lateral_stiffness_n_per_mm", "bending_stiffness_nmm_per_rad",
                  "torsional_stiffness_nmm_per_rad"):
            if not getattr(self, k) > 0:
                raise ValueError(f"screw {k} must be > 0")
        return self


class ScrewConfig(_Strict):
    node: int
    direction: Vec3  # into the bone


class AttachmentConfig(_Strict):
    frame: Literal["image", "base"] = "image"   # of nodes_mm, screw directions, robot_com_mm,
    nodes_mm: list[Vec3]                        # skull_inward_normal and y_ref (gravity: image)
    mount_node: int = 0
    sections: dict[str, SectionConfig]
    beams: list[BeamConfig]
    screw: ScrewPropsConfig
    screws: list[ScrewConfig]
    stiffness_range: tuple[float, float] = (0.75, 1.0)
    factor_mode: Literal["per_screw", "per_kind", "single"] = "per_screw"
    robot_mass_kg: float = 0.0
    gravity_direction: Vec3 | None = None    # image space; None: the case's placement.gravity_direction
    skull_inward_normal: Vec3 = (1.0, 0.0, 0.0)
    robot_com_mm: Vec3 | None = None

    @model_validator(mode="after")
    def _check(self):
        for b in self.beams:
            if b.section not in self.sections:
                raise ValueError(f"beam {list(b.nodes)} uses unknown section {b.section!r}")
        if self.robot_mass_kg < 0:
            raise ValueError("robot_mass_kg must be >= 0")
        return self

    def build(self, rotation: np.ndarray | None = None, origin: np.ndarray | None = None,
              gravity: np.ndarray | None = None) -> Attachment:
        """The attachment in image space: with `frame: base`, its points and directions are moved
        by the robot base pose (rotation R, origin t: p_image = R p_base + t), so the frame and the
        screw sites follow the robot wherever the case places it. `gravity` (image space) is the
        case's, used where the block gives none."""
        g = self.gravity_direction if self.gravity_direction is not None else gravity
        if g is None and self.robot_mass_kg > 0:
            raise ValueError("the robot's weight needs the direction of gravity in this CT: give the case's "
                             "placement.gravity_direction (image space, LPS)")
        R = np.eye(3) if rotation is None or self.frame == "image" else np.asarray(rotation, float)
        t = np.zeros(3) if origin is None or self.frame == "image" else np.asarray(origin, float)

        def point(p):
            return None if p is None else np.asarray(p, float) @ R.T + t

        def direction(d):
            return None if d is None else np.asarray(d, float) @ R.T
        secs = {k: v.build() for k, v in self.sections.items()}
        nodes = np.asarray(self.nodes_mm, dtype=float)

        def y_ref(b):
            """A beam's section reference in image space; by default element_axes' rule (z, or y
            along z), taken in the frame the nodes are given in, so it turns with the base."""
            if b.y_ref is not None or self.frame == "image":
                return direction(b.y_ref)
            x = nodes[b.nodes[1]] - nodes[b.nodes[0]]
            x = x / max(np.linalg.norm(x), 1e-300)
            return direction([0.0, 0.0, 1.0] if abs(x[2]) < 0.9 else [0.0, 1.0, 0.0])
        beams = [Beam(tuple(b.nodes), secs[b.section], y_ref(b)) for b in self.beams]
        sp = self.screw
        screws = [Screw(s.node, direction(s.direction), sp.free_length_mm, sp.diameter_mm,
                        sp.E_mpa, sp.axial_stiffness_n_per_mm, sp.lateral_stiffness_n_per_mm,
                        sp.bending_stiffness_nmm_per_rad, sp.torsional_stiffness_nmm_per_rad)
                  for s in self.screws]
        return Attachment(point(self.nodes_mm), beams, self.mount_node, screws, self.stiffness_range,
                          self.factor_mode, self.robot_mass_kg, (0.0, 0.0, -1.0) if g is None else g,
                          direction(self.skull_inward_normal), point(self.robot_com_mm))


class RobotConfig(SourceConfig):
    type: Literal["robot"]
    joints: list[JointConfig]
    tool_tip_mm: Vec3
    spindle_axis: Vec3 | None = None
    tip_calibration_std_mm: ScalarOrVec3 = 0.0
    base_translation_mm: Vec3 | None = None     # None: the case's placement.robot_base (or the origin)
    base_rotation_deg: Vec3 | None = None
    base_axes: tuple[Vec3, Vec3, Vec3] | None = None
    redundancy: RedundancyConfig = RedundancyConfig()
    async_control_mm: ScalarOrVec3 = 0.0
    tip_force_n: float = 0.0
    safety_factor: float = 1.0
    force_from_density: DensityConfig | None = None
    attachment: AttachmentConfig | None = None

    @field_validator("tip_calibration_std_mm", "async_control_mm")
    @classmethod
    def _nn3(cls, v, info):
        return _nonneg(v, info.field_name)

    @model_validator(mode="after")
    def _check(self):
        if not self.joints:
            raise ValueError("joints: at least one joint is needed")
        if self.base_rotation_deg is not None and self.base_axes is not None:
            raise ValueError("give base_rotation_deg or base_axes, not both")
        if self.tip_force_n < 0 or self.safety_factor < 0:
            raise ValueError("tip_force_n and safety_factor must be >= 0")
        return self

    def base_rotation(self) -> np.ndarray:
        return base_rotation(self.base_axes, self.base_rotation_deg)

    @property
    def gives_base(self) -> bool:
        return any(v is not None for v in (self.base_translation_mm, self.base_axes, self.base_rotation_deg))


def base_rotation(axes=None, rotation_deg=None) -> np.ndarray:
    """The robot base's rotation (columns = its x, y, z axes in image space) from three axes or a
    rotation vector in degrees; the identity when neither is given."""
    if axes is not None:
        m = np.asarray(axes, dtype=float).T  # columns = base axes in image space
        if not np.allclose(m.T @ m, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
            raise ValueError("base axes must be orthonormal unit vectors forming a right-handed frame")
        return m
    if rotation_deg is not None:
        return rotvec_to_matrix(np.asarray(rotation_deg, float) * DEG)
    return np.eye(3)
