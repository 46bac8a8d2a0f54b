"""The `robot` source: kinematic errors, joint/link compliance and skull attachment of a serial
image-guided robot (D 3.3, 3.4, D 4-15). Kinematics: `errormodels.kinematics`; frame and screws:
`errormodels.attachment`.

Budget block (image space = the CT's physical frame, LPS, mm; joint units: mm for prismatic,
deg for revolute joints; stiffness N/mm for prismatic motion, N mm/rad for rotations):

    - type: robot
      base_translation_mm: [-75, 0, 0]     # robot base origin in image space (omit all three to
      base_axes: [[0, 1, 0], [0, 0, -1], [-1, 0, 0]]   # take the case's placement.robot_base;
      # base_rotation_deg: [rx, ry, rz]    #   giving both is refused)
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
        frame: base                        # nodes, screw directions, y_ref, skull normal and com in the
                                           # robot base frame (they move with it); `image`: image space
        nodes_mm: [[0, 0, 0], [0, -40, 0], ...]   # node `mount_node` = robot base
        mount_node: 0
        sections: {leg: {E_mpa: 69000, G_mpa: 26000, round_mm: 8.0}, ...}  # or rect_mm: [b, h],
                                           # tube_mm: [do, di], or A_mm2, Iy_mm4, Iz_mm4, J_mm4
        beams: [{nodes: [0, 1], section: spoke, y_ref: [0, 0, 1]}, ...]   # y_ref optional
        screw: {free_length_mm: 5, diameter_mm: 2, E_mpa: 110000,        # the screw-bone interface:
                axial_stiffness_n_per_mm: 800, lateral_stiffness_n_per_mm: 300,
                bending_stiffness_nmm_per_rad: 2000, torsional_stiffness_nmm_per_rad: 500}
        screws: [{node: 4, direction: [0, -0.2873, -0.9578]}, ...]   # into the bone
        stiffness_range: [0.75, 1.0]       # per-trial factors on the interface stiffnesses
        factor_mode: per_screw             # | per_kind (axial, lateral, torsional) | single
        robot_mass_kg: 1.5
        # gravity_direction: [0.866, 0.5, 0]   # image space; default: the case's placement.gravity_direction
        skull_inward_normal: [0, 0, -1]    # weight component along it (into the skull) dropped
        robot_com_mm: [0, 0, 25]           # where the weight acts (default: the mount node)

Model. For a target p the nominal IK gives q(p) (`redundancy` sets the revolute joint). The true
tip is FwdKin(q*, G*, u*) + e_ctrl (D 12) with q* = q + homing (shared) + backlash (+-b, per point)
+ encoder rounding (uniform +-res/2, per point), G* the origins / tip offset plus additive
calibration errors (shared) and u* the joint axes rotated by small calibration rotations (shared).
Deflection: Delta p = [C_robot(q*) + C_attach(s)] f + C_attach(s) f_weight' (eqs. 13-15), with
C_robot = J chi^-1 J^T over real + virtual joints, f = F(p) u, u a random unit vector per point,
F = tip_force_n * safety_factor * density factor, s the trial's screw-bone interface factors.

Base form. theta = [homing (joints with std > 0), origin / tip calibration components (std > 0),
axis calibration components (std > 0), the interface factors s (no G: they act through the trial's
mount compliance), the mount's motion under the weight S(s) w (6, exact per trial, G = A(r)^T)],
G = the first-order sensitivities at (q(p), nominal geometry) for the kinematic parts: homing J_q,
lengths and axes d FwdKin / d G from the analytic geometric Jacobian (`Chain.geometric_jacobian`;
central differences are the tests' reference). Point terms (in this order, only those present):
'sign' J_q diag(b); 'uniform' J_q diag(res/2); 'uniform' diag(async bound); the force: 'mount'
F(p) C_robot(q) plus the trial's attachment compliance A^T S(s) A F(p) (errormodels.base), or
'sphere' F(p) C_robot(q) without an attachment. `exact_displacement` evaluates the full nonlinear
model above for given theta / xi (same layout), with C_robot at (q*, G*, u*). Nominal joint values
come from the nominal chain (the controller's model); an unreachable target raises ValueError
naming the point.
"""

from __future__ import annotations

import math

import numpy as np

from .base import ErrorSource, PointTerm, register
from .kinematics import PRISMATIC, REVOLUTE, Chain, Joint
from .robot_config import RobotConfig


def _vec3(v) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, dtype=float), (3,)).copy()


def _placed_chain(c: RobotConfig, context) -> tuple[Chain, np.ndarray, np.ndarray]:
    """The configured chain on its base pose: the case's placement.robot_base, else the config's
    own (refused when both give one). (chain, base rotation, base origin)."""
    joints = []
    for i, jc in enumerate(c.joints):
        lim = None if jc.limits is None else (jc.limits[0] * jc.unit, jc.limits[1] * jc.unit)
        joints.append(Joint(jc.type, np.asarray(jc.axis, float), np.asarray(jc.origin_mm, float), lim,
                            jc.name or f"{i + 1}"))
    placed = getattr(context, "robot_base", None)
    if placed is not None and c.gives_base:
        raise ValueError(f"the robot base pose is given twice: here and in the case's placement.robot_base "
                         f"({context.robot_base_from}); keep the case's")
    if placed is not None:
        rot, origin = (np.asarray(v, float) for v in placed)
    else:
        rot = c.base_rotation()
        origin = np.asarray(c.base_translation_mm if c.base_translation_mm is not None else (0.0, 0.0, 0.0), float)
    chain = Chain(tuple(joints), np.asarray(c.tool_tip_mm, float),
                  None if c.spindle_axis is None else np.asarray(c.spindle_axis, float), rot, origin)
    return chain, rot, origin


@register
class Robot(ErrorSource):
    type_name = "robot"
    costly_form = True
    Config = RobotConfig

    def __init__(self, config: RobotConfig, context):
        super().__init__(config, context)
        c = config
        self.chain, rot, origin = _placed_chain(c, context)
        self.rule = c.redundancy.build()
        if self.chain.kinds.count(PRISMATIC) != 3:
            raise ValueError("robot: inverse kinematics needs exactly 3 prismatic joints (the revolute "
                             f"ones are set by `redundancy`), got {self.chain.kinds.count(PRISMATIC)}")
        probe = np.array([[1.0e4, 0.0, 0.0]])  # any point away from an approach point
        self.rule.revolute_values(self.chain, probe, [i for i, k in enumerate(self.chain.kinds)
                                                      if k == REVOLUTE])  # validates the rule
        self._joint_errors(c)
        # force
        self.force = float(c.tip_force_n * c.safety_factor)
        if c.force_from_density is not None:
            if context is None or context.image is None or context.grid is None:
                raise ValueError("force_from_density needs the CT image (context.image and context.grid)")
        gravity = getattr(context, "gravity", None)
        if gravity is not None and c.attachment is not None and c.attachment.gravity_direction is not None:
            raise ValueError(f"the direction of gravity is given twice: attachment.gravity_direction and the case's "
                             f"placement.gravity_direction ({context.gravity_from}); keep the case's")
        self.attachment = c.attachment.build(rot, origin, gravity) if c.attachment is not None else None
        self.has_weight = self.attachment is not None and self.attachment.robot_mass_kg > 0
        self._layout()
        self._cache_key = None
        self._cache_val = None

    def _joint_errors(self, c: RobotConfig) -> None:
        """Stiffness (the full joint vector, D 11), the joints' own errors (internal units) and the
        geometric calibration's standard deviations [o_1..o_n, c, delta_1..delta_n]."""
        k = []
        for jc in c.joints:
            k.append(math.inf if jc.stiffness is None else float(jc.stiffness))
            k += jc.virtual_list()
        self.stiffness = np.asarray(k)
        self.has_compliance = bool(np.any(np.isfinite(self.stiffness)))
        if self.has_compliance:
            self.chain._virtual_axes(np.zeros((1, self.chain.n)))  # u_phi defined?
        unit = np.array([jc.unit for jc in c.joints])
        self.backlash = np.array([jc.backlash for jc in c.joints]) * unit
        self.homing_std = np.array([jc.homing_std for jc in c.joints]) * unit
        self.encoder_half = 0.5 * np.array([jc.encoder_resolution for jc in c.joints]) * unit
        self.async_bound = _vec3(c.async_control_mm)
        geo_std = np.concatenate([np.concatenate([_vec3(jc.origin_calibration_std_mm) for jc in c.joints]),
                                  _vec3(c.tip_calibration_std_mm),
                                  np.concatenate([_vec3(jc.axis_calibration_std_rad) for jc in c.joints])])
        self.geo_index = np.flatnonzero(geo_std > 0)
        self.geo_std = geo_std[self.geo_index]
        self.home_index = np.flatnonzero(self.homing_std > 0)

    def _layout(self) -> None:
        """Where each part lives: the shared parameters' slices and the per-point terms."""
        n_att = self.attachment.n_factors if self.attachment is not None else 0
        self._slices = {}
        pos = 0
        for key, size in (("home", len(self.home_index)), ("geo", len(self.geo_index)),
                          ("att", n_att), ("weight", 6 if self.has_weight else 0)):
            self._slices[key] = slice(pos, pos + size)
            pos += size
        self.shared_dim = pos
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
        self.has_mount = "force" in self._terms and self.attachment is not None

    # --- helpers -----------------------------------------------------------------------------
    def joint_values(self, points: np.ndarray) -> np.ndarray:
        """Nominal IK (P, n); ValueError naming an unreachable point."""
        try:
            return self.chain.inverse(points, self.rule)
        except ValueError as exc:
            raise ValueError(f"{self.name}: {exc}") from None

    def evaluable(self, points):
        """Inside the robot's workspace (every joint within its limits)."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        try:
            return self.chain.within_limits(self.chain.inverse(points, self.rule, check=False)).all(axis=1)
        except ValueError:                               # a singular configuration
            return np.zeros(len(points), dtype=bool)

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
        if self.has_weight:
            G[:, :, self._slices["weight"]] = np.swapaxes(self.attachment.transfer(points), 1, 2)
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
                terms.append(PointTerm("uniform", self.along_ct_axes(L)))
            elif t == "force":         # the force's direction drawn along the CT's axes: f = F D u
                C = self._robot_compliance(self.chain, q, Jfull) * self.force_magnitude(points)[:, None, None]
                terms.append(PointTerm("mount" if self.has_mount else "sphere",
                                       C if self.ct_axes is None else C @ self.ct_axes))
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
            theta[:, s["att"]] = self.attachment.draw_factors(rng, n_trials)
            if self.has_weight:
                theta[:, s["weight"]] = self.attachment.weight_motions(theta[:, s["att"]])
        return theta

    def stiffness_factors(self, theta: np.ndarray) -> np.ndarray:
        """Screw-bone interface factors (T, n_factors) in drawn theta (in [0.75, 1] by default)."""
        return np.atleast_2d(theta)[:, self._slices["att"]]

    # the mount term along the CT's axes D (errormodels.base): arms D^T r, compliances T^T S T with
    # T = diag(D, det(D) D) (r x u turns with det D); the engine turns the result back by `mount_axes`
    def mount_arms(self, points):
        points = np.atleast_2d(np.asarray(points, dtype=float))
        r = points - self.attachment.mount
        if self.ct_axes is not None:
            r = r @ self.ct_axes
        return np.concatenate([r, self.force_magnitude(points)[:, None]], axis=1)

    def _along_ct(self, S):
        d = self.ct_axes
        if d is None:
            return S
        T = np.zeros((6, 6))            # the moment is a pseudo-vector: det D for an improper D
        T[:3, :3], T[3:, 3:] = d, np.linalg.det(d) * d
        return T.T @ S @ T

    def mount_compliances(self, theta):
        return self._along_ct(self.attachment.mount_compliances(self.stiffness_factors(theta)))

    def envelope(self):
        return self._along_ct(self.attachment.envelope())

    @property
    def mount_axes(self):
        return self.ct_axes

    def components(self):
        """The attachment: the frame and screws under the weight and under the milling force."""
        if self.attachment is None:
            return {}
        w = self._slices["weight"]
        return {"attachment": (np.arange(w.start, w.stop), self.has_mount)}

    def shared_sensitivity(self, points):
        return self._linear(points)["G"].copy()

    def point_terms(self, points):
        return list(self._linear(points)["terms"])

    def point_layout(self):
        sizes = {"backlash": ("sign", int(np.count_nonzero(self.backlash > 0))),
                 "encoder": ("uniform", int(np.count_nonzero(self.encoder_half > 0))),
                 "async": ("uniform", int(np.count_nonzero(self.async_bound > 0))),
                 "force": ("mount" if self.has_mount else "sphere", 3)}
        return [sizes[t] for t in self._terms]

    def exact_displacement(self, points, theta, xi):
        """The nonlinear model (T, P, 3) for theta (T, shared_dim) and xi in `point_terms` order."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        T, P, n = len(theta), len(points), self.chain.n
        q0 = self._linear(points)["q"]
        xi_by = dict(zip(self._terms, xi, strict=True))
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
                a = np.zeros((P, 3))
                a[:, idx] = xi_by["async"][t] * self.async_bound[idx]
                e += a if self.ct_axes is None else a @ self.ct_axes.T
            if "force" in xi_by:
                f = xi_by["force"][t] * F[:, None]
                if self.ct_axes is not None:
                    f = f @ self.ct_axes.T
                C = self._robot_compliance(chain, qs)
                if self.attachment is not None:
                    C = C + self.attachment.tip_compliance(points, fac[t])
                e += np.einsum("pij,pj->pi", C, f)
            if self.has_weight:
                e += self.attachment.weight_displacement(points, fac[t])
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
