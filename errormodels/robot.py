"""The `robot` source: kinematic errors, joint/link compliance and skull attachment of a serial
image-guided robot (D 3.3, 3.4, D 4-15). Kinematics: `errormodels.kinematics`; frame and screws:
`errormodels.attachment`.

Budget block (image space = the CT's physical frame, LPS, mm; joint units: mm for prismatic,
deg for revolute joints; stiffness N/mm for prismatic motion, N mm/rad for rotations):

    - type: robot
      base_translation_mm: [-75, 0, 0]     # robot base origin in image space
      base_axes: [[0, 1, 0], [0, 0, -1], [-1, 0, 0]]   # base x, y, z axes in image space
      # base_rotation_deg: [rx, ry, rz]    #   or a rotation vector (deg) instead of base_axes
      joints:
        - {name: x, type: prismatic, axis: [1, 0, 0], origin_mm: [0, 0, 0], limits: [-30, 30],
           backlash: 0.006, homing_std: 0.005, encoder_resolution: 0.001, stiffness: 20000,
           virtual_stiffness: [1.5e7, 1.5e7, 1.5e7],
           origin_calibration_std_mm: 0.04, axis_calibration_std_rad: 1.0e-4}
        - {name: y, ..., axis: [0, 1, 0], origin_mm: [0, 0, 20]}      # as x
        - {name: z, ..., axis: [0, 0, 1], origin_mm: [0, 0, 20]}      # as x
        - {name: tilt, type: revolute, axis: [1, 0, 0], origin_mm: [0, 0, -20], limits: [-30, 30],
           backlash: 0.0, homing_std: 0.004, encoder_resolution: 0.001, stiffness: 1.5e6,
           virtual_stiffness: 2.0e7, origin_calibration_std_mm: 0.04,
           axis_calibration_std_rad: 1.0e-4}
      tool_tip_mm: [0, 0, -95]             # tip in the last joint's frame
      spindle_axis: [0, 0, -1]             # default: direction of tool_tip_mm
      tip_calibration_std_mm: 0.03
      redundancy: {rule: fixed, angle_deg: 0}   # | {rule: spindle_direction, direction: [...]}
                                           # | {rule: aim_from_point, point_mm: [...]}
      async_control_mm: 0.015              # uniform bound at the tip, per image axis (scalar or 3)
      tip_force_n: 12.0                    # milling force magnitude, random direction per point
      safety_factor: 2.0
      force_from_density: {hu: [0, 1500], factor: [0.3, 1.0], radius_vox: 1}   # optional
      attachment:                          # optional (D 3.4.2): frame + bone screws
        nodes_mm: [[-75, 0, 0], [-75, 0, 40], ...]   # image space; node `mount_node` = robot base
        mount_node: 0
        sections: {leg: {E_mpa: 69000, G_mpa: 26000, round_mm: 8.0}, ...}  # or rect_mm: [b, h],
                                           # tube_mm: [do, di], or A_mm2, Iy_mm4, Iz_mm4, J_mm4
        beams: [{nodes: [0, 1], section: spoke, y_ref: [0, 0, 1]}, ...]   # y_ref optional
        screw: {free_length_mm: 5, diameter_mm: 2, E_mpa: 110000,
                axial_stiffness_n_per_mm: 800, torsional_stiffness_nmm_per_rad: 500}
        screws: [{node: 4, direction: [0.9578, 0, 0.2873]}, ...]   # into the bone
        stiffness_range: [0.75, 1.0]       # per-trial factors on axial + torsional stiffness
        factor_mode: per_screw             # | per_kind (one axial, one torsional) | single
        linearise_at: mean                 # | weakest (force compliance at 0.75: conservative)
        robot_mass_kg: 1.5
        gravity_direction: [0.866, 0.5, 0] # image space
        skull_inward_normal: [1, 0, 0]     # weight component along it (into the skull) dropped
        robot_com_mm: [-100, 0, 0]         # where the weight acts (default: the mount node)

Model. For a target p the nominal IK gives q(p) (`redundancy` sets the revolute joint). The true
tip is FwdKin(q*, G*, u*) + e_ctrl (D 12) with q* = q + homing (shared) + backlash (+-b, per point)
+ encoder rounding (uniform +-res/2, per point), G* the origins / tip offset plus additive
calibration errors (shared) and u* the joint axes rotated by small calibration rotations (shared).
Deflection: Delta p = [C_robot(q*) + C_attach(s)] f + C_attach(s) f_weight' (D 13-15), with
C_robot = J chi^-1 J^T over real + virtual joints, f = F(p) u, u a random unit vector per point,
F = tip_force_n * safety_factor * density factor.

Base form. theta = [homing (joints with std > 0), origin / tip calibration components (std > 0),
axis calibration components (std > 0), attachment factors s - s_bar, 1 (weight constant)],
G = the first-order sensitivities at (q(p), nominal geometry, s_bar): homing J_q, lengths and axes
d FwdKin / d G by central differences, attachment as in `errormodels.attachment`. Point terms (in
this order, only those present): 'sign' J_q diag(b); 'uniform' J_q diag(res/2); 'uniform'
diag(async bound); 'sphere' F(p) [C_robot(q) + C_attach,mean] (the attachment compliance averaged
over the stiffness draws, see `errormodels.attachment`). `exact_displacement` evaluates the full
nonlinear model above for given theta / xi (same layout), with C_robot at (q*, G*, u*) and the
attachment solved for the trial's screw factors. Nominal joint values come from the nominal chain
(the controller's model); an unreachable target raises ValueError naming the point.
"""

from __future__ import annotations

import math
from typing import Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, field_validator, model_validator

from .attachment import Attachment, Beam, Screw, Section
from .base import ErrorSource, PointTerm, SourceConfig, register
from .kinematics import PRISMATIC, REVOLUTE, Chain, Joint, RedundancyRule, rotvec_to_matrix

Vec3 = tuple[float, float, float]
ScalarOrVec3 = Union[float, Vec3]
DEG = math.pi / 180.0


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _nonneg(v, key):
    arr = np.broadcast_to(np.asarray(v, dtype=float), (3,)) if v is not None else np.zeros(3)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{key} must be finite and >= 0")
    return v


class JointConfig(_Strict):
    name: Optional[str] = None
    type: Literal["prismatic", "revolute"]
    axis: Vec3
    origin_mm: Vec3 = (0.0, 0.0, 0.0)
    limits: Optional[tuple[float, float]] = None  # mm | deg
    backlash: float = 0.0  # +-b, mm | deg
    homing_std: float = 0.0  # mm | deg
    encoder_resolution: float = 0.0  # one count, mm | deg (error uniform +-res/2)
    stiffness: Optional[float] = None  # along/about the motion; None = rigid
    virtual_stiffness: Union[None, float, list[Optional[float]]] = None  # prismatic: 3 values, revolute: 1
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
    angle_deg: Union[float, list[float]] = 0.0  # 'fixed' (and fallback of the other rules)
    direction: Optional[Vec3] = None  # 'spindle_direction', image space
    point_mm: Optional[Vec3] = None  # 'aim_from_point', image space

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
    G_mpa: Optional[float] = None  # default E / (2 (1 + 0.33))
    rect_mm: Optional[tuple[float, float]] = None  # width along local y, height along local z
    round_mm: Optional[float] = None  # solid round, diameter
    tube_mm: Optional[tuple[float, float]] = None  # outer, inner diameter
    A_mm2: Optional[float] = None
    Iy_mm4: Optional[float] = None
    Iz_mm4: Optional[float] = None
    J_mm4: Optional[float] = None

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
    y_ref: Optional[Vec3] = None  # reference for the local y axis


class ScrewPropsConfig(_Strict):
    free_length_mm: float
    diameter_mm: float
    E_mpa: float
    axial_stiffness_n_per_mm: float
    torsional_stiffness_nmm_per_rad: float

    @model_validator(mode="after")
    def _check(self):
        for k in ("free_length_mm", "diameter_mm", "E_mpa", "axial_stiffness_n_per_mm",
                  "torsional_stiffness_nmm_per_rad"):
            if not getattr(self, k) > 0:
                raise ValueError(f"screw {k} must be > 0")
        return self


class ScrewConfig(_Strict):
    node: int
    direction: Vec3  # into the bone


class AttachmentConfig(_Strict):
    nodes_mm: list[Vec3]
    mount_node: int = 0
    sections: dict[str, SectionConfig]
    beams: list[BeamConfig]
    screw: ScrewPropsConfig
    screws: list[ScrewConfig]
    stiffness_range: tuple[float, float] = (0.75, 1.0)
    factor_mode: Literal["per_screw", "per_kind", "single"] = "per_screw"
    linearise_at: Literal["mean", "weakest"] = "mean"
    robot_mass_kg: float = 0.0
    gravity_direction: Vec3 = (0.0, 1.0, 0.0)
    skull_inward_normal: Vec3 = (1.0, 0.0, 0.0)
    robot_com_mm: Optional[Vec3] = None

    @model_validator(mode="after")
    def _check(self):
        for b in self.beams:
            if b.section not in self.sections:
                raise ValueError(f"beam {list(b.nodes)} uses unknown section {b.section!r}")
        if self.robot_mass_kg < 0:
            raise ValueError("robot_mass_kg must be >= 0")
        return self

    def build(self) -> Attachment:
        secs = {k: v.build() for k, v in self.sections.items()}
        beams = [Beam(tuple(b.nodes), secs[b.section], b.y_ref) for b in self.beams]
        sp = self.screw
        screws = [Screw(s.node, np.asarray(s.direction, float), sp.free_length_mm, sp.diameter_mm,
                        sp.E_mpa, sp.axial_stiffness_n_per_mm, sp.torsional_stiffness_nmm_per_rad)
                  for s in self.screws]
        return Attachment(self.nodes_mm, beams, self.mount_node, screws, self.stiffness_range,
                          self.factor_mode, self.robot_mass_kg, self.gravity_direction,
                          self.skull_inward_normal, self.robot_com_mm, self.linearise_at)


class RobotConfig(SourceConfig):
    type: Literal["robot"]
    joints: list[JointConfig]
    tool_tip_mm: Vec3
    spindle_axis: Optional[Vec3] = None
    tip_calibration_std_mm: ScalarOrVec3 = 0.0
    base_translation_mm: Vec3 = (0.0, 0.0, 0.0)
    base_rotation_deg: Optional[Vec3] = None
    base_axes: Optional[tuple[Vec3, Vec3, Vec3]] = None
    redundancy: RedundancyConfig = RedundancyConfig()
    async_control_mm: ScalarOrVec3 = 0.0
    tip_force_n: float = 0.0
    safety_factor: float = 1.0
    force_from_density: Optional[DensityConfig] = None
    attachment: Optional[AttachmentConfig] = None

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
        if self.base_axes is not None:
            m = np.asarray(self.base_axes, dtype=float).T  # columns = base axes in image space
            if not np.allclose(m.T @ m, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
                raise ValueError("base_axes must be orthonormal unit vectors forming a right-handed frame")
            return m
        if self.base_rotation_deg is not None:
            return rotvec_to_matrix(np.asarray(self.base_rotation_deg, float) * DEG)
        return np.eye(3)


def _vec3(v) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, dtype=float), (3,)).copy()


@register
class Robot(ErrorSource):
    type_name = "robot"
    Config = RobotConfig

    def __init__(self, config: RobotConfig, context):
        super().__init__(config, context)
        c = config
        joints = []
        for i, jc in enumerate(c.joints):
            lim = None if jc.limits is None else (jc.limits[0] * jc.unit, jc.limits[1] * jc.unit)
            joints.append(Joint(jc.type, np.asarray(jc.axis, float), np.asarray(jc.origin_mm, float), lim,
                                jc.name or f"{i + 1}"))
        self.chain = Chain(tuple(joints), np.asarray(c.tool_tip_mm, float),
                           None if c.spindle_axis is None else np.asarray(c.spindle_axis, float),
                           c.base_rotation(), np.asarray(c.base_translation_mm, float))
        self.rule = c.redundancy.build()
        n = self.chain.n
        if self.chain.kinds.count(PRISMATIC) != 3:
            raise ValueError("robot: inverse kinematics needs exactly 3 prismatic joints (the revolute "
                             f"ones are set by `redundancy`), got {self.chain.kinds.count(PRISMATIC)}")
        probe = np.array([[1.0e4, 0.0, 0.0]])  # any point away from an approach point
        self.rule.revolute_values(self.chain, probe, [i for i, k in enumerate(self.chain.kinds)
                                                      if k == REVOLUTE])  # validates the rule
        # stiffness (full vector, D 11)
        k = []
        for jc in c.joints:
            k.append(math.inf if jc.stiffness is None else float(jc.stiffness))
            k += jc.virtual_list()
        self.stiffness = np.asarray(k)
        self.has_compliance = bool(np.any(np.isfinite(self.stiffness)))
        if self.has_compliance:
            self.chain._virtual_axes(np.zeros((1, n)))  # u_phi defined?
        # joint errors (internal units)
        unit = np.array([jc.unit for jc in c.joints])
        self.backlash = np.array([jc.backlash for jc in c.joints]) * unit
        self.homing_std = np.array([jc.homing_std for jc in c.joints]) * unit
        self.encoder_half = 0.5 * np.array([jc.encoder_resolution for jc in c.joints]) * unit
        self.async_bound = _vec3(c.async_control_mm)
        # geometric calibration: [o_1..o_n, c, delta_1..delta_n]
        geo_std = np.concatenate([np.concatenate([_vec3(jc.origin_calibration_std_mm) for jc in c.joints]),
                                  _vec3(c.tip_calibration_std_mm),
                                  np.concatenate([_vec3(jc.axis_calibration_std_rad) for jc in c.joints])])
        self.geo_index = np.flatnonzero(geo_std > 0)
        self.geo_std = geo_std[self.geo_index]
        self.home_index = np.flatnonzero(self.homing_std > 0)
        # force
        self.force = float(c.tip_force_n * c.safety_factor)
        if c.force_from_density is not None:
            if context is None or context.image is None or context.grid is None:
                raise ValueError("force_from_density needs the CT image (context.image and context.grid)")
        self.attachment = c.attachment.build() if c.attachment is not None else None
        self.has_weight = self.attachment is not None and self.attachment.robot_mass_kg > 0
        # theta layout
        n_att = self.attachment.n_factors if self.attachment is not None else 0
        self._slices = {}
        pos = 0
        for key, size in (("home", len(self.home_index)), ("geo", len(self.geo_index)),
                          ("att", n_att), ("bias", 1 if self.has_weight else 0)):
            self._slices[key] = slice(pos, pos + size)
            pos += size
        self.shared_dim = pos
        # point-term layout
        self._terms = []
        if np.any(self.backlash > 0):
            self._terms.append("backlash")
        if np.any(self.encoder_half > 0):
            self._terms.append("encoder")
        if np.any(self.async_bound > 0):
            self._terms.append("async")
        if self.force > 0 and (self.has_compliance or self.attachment is not None):
            self._terms.append("force")
        self.has_point_terms = bool(self._terms)
        self._cache_key = None
        self._cache_val = None

    # --- helpers -----------------------------------------------------------------------------
    def joint_values(self, points: np.ndarray) -> np.ndarray:
        """Nominal IK (P, n); ValueError naming an unreachable point."""
        try:
            return self.chain.inverse(points, self.rule)
        except ValueError as exc:
            raise ValueError(f"{self.name}: {exc}") from None

    def force_magnitude(self, points: np.ndarray) -> np.ndarray:
        """F(p) = tip_force_n * safety_factor * density factor (P,)."""
        points = np.atleast_2d(points)
        cfg = self.config.force_from_density
        if cfg is None:
            return np.full(len(points), self.force)
        img = np.asarray(self.context.image, dtype=float)
        idx = np.rint(self.context.grid.physical_to_index(points)).astype(int)
        r = cfg.radius_vox
        shape = np.asarray(img.shape)
        total = np.zeros(len(points))
        count = 0
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                for dk in range(-r, r + 1):
                    ii = np.clip(idx + np.array([di, dj, dk]), 0, shape - 1)
                    total += img[ii[:, 0], ii[:, 1], ii[:, 2]]
                    count += 1
        hu = total / count
        h0, h1 = cfg.hu
        f0, f1 = cfg.factor
        frac = np.clip((hu - h0) / (h1 - h0), 0.0, 1.0)
        return self.force * (f0 + (f1 - f0) * frac)

    def _robot_compliance(self, chain: Chain, q: np.ndarray, J: np.ndarray | None = None) -> np.ndarray:
        if not self.has_compliance:
            return np.zeros((len(q), 3, 3))
        return chain.compliance(q, self.stiffness, J)

    def _linear(self, points: np.ndarray) -> dict:
        points = np.atleast_2d(np.asarray(points, dtype=float))
        key = (points.shape, hash(points.tobytes()))
        if key == self._cache_key:
            return self._cache_val
        q = self.joint_values(points)
        P = len(points)
        Jfull = self.chain.full_jacobian(q)
        Jq = Jfull[:, :, self.chain.real_columns()]
        G = np.zeros((P, 3, self.shared_dim))
        G[:, :, self._slices["home"]] = Jq[:, :, self.home_index]
        if len(self.geo_index):
            G[:, :, self._slices["geo"]] = self.chain.geometric_jacobian(q)[:, :, self.geo_index]
        terms = []
        C = None
        if self.attachment is not None:
            if self.has_weight:
                const, cols = self.attachment.weight_sensitivity(points)
                G[:, :, self._slices["att"]] = cols
                G[:, :, self._slices["bias"]] = const[:, :, None]
        for t in self._terms:
            if t == "backlash":
                idx = np.flatnonzero(self.backlash > 0)
                terms.append(PointTerm("sign", Jq[:, :, idx] * self.backlash[idx]))
            elif t == "encoder":
                idx = np.flatnonzero(self.encoder_half > 0)
                terms.append(PointTerm("uniform", Jq[:, :, idx] * self.encoder_half[idx]))
            elif t == "async":
                idx = np.flatnonzero(self.async_bound > 0)
                L = np.zeros((P, 3, len(idx)))
                L[:, idx, np.arange(len(idx))] = self.async_bound[idx]
                terms.append(PointTerm("uniform", L))
            elif t == "force":
                C = self._robot_compliance(self.chain, q, Jfull)
                if self.attachment is not None:
                    C = C + self.attachment.tip_compliance(points)
                terms.append(PointTerm("sphere", C * self.force_magnitude(points)[:, None, None]))
        out = {"q": q, "G": G, "terms": terms}
        self._cache_key, self._cache_val = key, out
        return out

    # --- base interface ----------------------------------------------------------------------
    def draw_shared(self, rng, n_trials):
        theta = np.zeros((n_trials, self.shared_dim))
        s = self._slices
        theta[:, s["home"]] = rng.standard_normal((n_trials, len(self.home_index))) * self.homing_std[self.home_index]
        theta[:, s["geo"]] = rng.standard_normal((n_trials, len(self.geo_index))) * self.geo_std
        if self.attachment is not None:
            theta[:, s["att"]] = self.attachment.draw_factors(rng, n_trials) - self.attachment.nominal_factors
        theta[:, s["bias"]] = 1.0
        return theta

    def stiffness_factors(self, theta: np.ndarray) -> np.ndarray:
        """Screw stiffness factors (T, n_factors) in drawn theta (in [0.75, 1] by default). Without a
        robot weight their G columns are zero (they act only through the dropped bilinear term) but
        they stay in theta so that `exact_displacement` sees them."""
        theta = np.atleast_2d(theta)
        return theta[:, self._slices["att"]] + self.attachment.nominal_factors

    def shared_sensitivity(self, points):
        return self._linear(points)["G"].copy()

    def point_terms(self, points):
        return list(self._linear(points)["terms"])

    def exact_displacement(self, points, theta, xi):
        """The nonlinear model (T, P, 3) for theta (T, shared_dim) and xi in `point_terms` order."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        T, P, n = len(theta), len(points), self.chain.n
        q0 = self._linear(points)["q"]
        xi_by = dict(zip(self._terms, xi))
        s = self._slices
        if self.attachment is not None:
            fac = self.stiffness_factors(theta)
        F = self.force_magnitude(points) if "force" in self._terms else None
        geo0 = self.chain.geometric_vector()
        n_len = 3 * n + 3
        out = np.zeros((T, P, 3))
        for t in range(T):
            dq = np.zeros((P, n))
            home = np.zeros(n)
            home[self.home_index] = theta[t, s["home"]]
            dq += home
            if "backlash" in xi_by:
                idx = np.flatnonzero(self.backlash > 0)
                dq[:, idx] += xi_by["backlash"][t] * self.backlash[idx]
            if "encoder" in xi_by:
                idx = np.flatnonzero(self.encoder_half > 0)
                dq[:, idx] += xi_by["encoder"][t] * self.encoder_half[idx]
            dg = np.zeros(len(geo0))
            dg[self.geo_index] = theta[t, s["geo"]]
            chain = self.chain.perturbed(d_origins=dg[:3 * n], d_tip=dg[3 * n:n_len],
                                         d_axes=dg[n_len:].reshape(n, 3))
            qs = q0 + dq
            e = chain.forward(qs) - points
            if "async" in xi_by:
                idx = np.flatnonzero(self.async_bound > 0)
                e[:, idx] += xi_by["async"][t] * self.async_bound[idx]
            if "force" in xi_by:
                f = xi_by["force"][t] * F[:, None]
                C = self._robot_compliance(chain, qs)
                if self.attachment is not None:
                    C = C + self.attachment.tip_compliance(points, fac[t])
                e += np.einsum("pij,pj->pi", C, f)
            if self.has_weight:
                e += theta[t, s["bias"]] * self.attachment.weight_displacement(points, fac[t])
            out[t] = e
        return out

    def describe(self):
        kinds = "".join("P" if k == PRISMATIC else "R" for k in self.chain.kinds)
        parts = [f"robot {kinds}", f"shared dim {self.shared_dim}", f"point terms {self._terms}"]
        if self.force:
            parts.append(f"tip force {self.force:g} N")
        if self.attachment is not None:
            parts.append(f"attachment {len(self.attachment.screws)} screws")
        return ", ".join(parts)
