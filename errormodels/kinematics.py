"""Serial-chain kinematics of an image-guided robot (D 3.3, 3.4.1, D 4-12).

Conventions (lengths mm, angles rad, forces N):

* The chain starts at the robot base, whose pose in image space is (R_b, t_b):
  p_image = R_b p_base + t_b.
* Joint j (j = 1..n) has a kind ('prismatic' or 'revolute'), a unit axis u_j and an origin offset
  o_j, both expressed in the frame of link j-1 (the frame carried by joint j-1; link 0 = base).
  Frame j is frame j-1 translated by o_j, then moved by the joint:
  prismatic: translated by q_j u_j; revolute: rotated by q_j about u_j (right hand).
  The tool tip is the point c (tool-tip offset) of the last frame; the spindle axis s is a unit
  vector of the last frame (the drill's direction).
* Geometric (calibration) parameters are the origins o_j, the tip offset c (link lengths /
  offsets, errors added, D 3.3) and one small rotation vector delta_j per joint axis: the true
  axis is u*_j = Rot(delta_j) u_j (the nominal unit vector multiplied by a small rotation, D 3.3).
  A tilt of a revolute axis acts only through the joint's motion (at q_j = 0 it changes nothing).
* Virtual joints (D 5-8, Abele et al.) are the off-axis compliances: a prismatic joint j carries
  three virtual revolute joints about the x, y, z axes of frame j, pivoting at the origin of
  frame j (the moving carriage); a revolute joint carries one about u_phi = u_j x s / |u_j x s|
  (the axis perpendicular to its axis and the spindle), pivoting at the joint. They are zero in
  the nominal kinematics and only enter the Jacobian / compliance; `forward(..., virtual=...)`
  still moves them, so the compliance can be checked against a finite difference.
  For 3 prismatic + 1 revolute joints the full joint vector (D 9) is
  [q1 a1 b1 g1, q2 a2 b2 g2, q3 a3 b3 g3, q4 phi4]: 14 entries, 14 x 14 stiffness chi (D 11).
* Jacobians: w.r.t. the joints (real and virtual) analytic, columns (D 7, 8)
  prismatic [u | x x r | y x r | z x r], revolute [u x r | u_phi x r], r = tip - joint pivot;
  w.r.t. the geometric parameters analytic too (`geometric_jacobian`; checked against central
  differences of `forward` in `geometric_jacobian_fd`).
* Inverse kinematics (`inverse`): the revolute joints are set by a `RedundancyRule` (the
  "redundant joint" rule), then the tip is affine in the prismatic joint values (prismatic joints
  do not rotate frames), so the prismatic values solve one 3 x 3 linear system per point: exact,
  FK(IK(p)) = p to rounding. Rules:
    fixed              every revolute joint at a configured angle;
    spindle_direction  the single revolute joint turns the spindle as close as possible to a fixed
                       image-space direction d (maximises s . d; closed form);
    aim_from_point     the same with d = (p - a) / |p - a|: the spindle points from a fixed
                       approach point a (e.g. the centre of the mastoid opening) to the target.
  Points that need a joint value outside its limits raise ValueError naming the point.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .rotations import axis_angle_matrix, matrix_to_rotvec, rotvec_to_matrix, skew

PRISMATIC, REVOLUTE = "prismatic", "revolute"


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=float).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"{what} must be a non-zero vector")
    return v / n


# --- the chain ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Joint:
    kind: str  # 'prismatic' | 'revolute'
    axis: np.ndarray  # unit, frame of link j-1
    origin: np.ndarray  # mm, frame of link j-1
    limits: tuple[float, float] | None = None  # mm or rad
    name: str = ""

    def __post_init__(self):
        if self.kind not in (PRISMATIC, REVOLUTE):
            raise ValueError(f"joint kind must be '{PRISMATIC}' or '{REVOLUTE}', got {self.kind!r}")
        object.__setattr__(self, "axis", _unit(self.axis, f"axis of joint {self.name or '?'}"))
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=float).reshape(3))

    @property
    def n_virtual(self) -> int:
        return 3 if self.kind == PRISMATIC else 1


@dataclass(frozen=True)
class Chain:
    joints: tuple[Joint, ...]
    tip: np.ndarray  # tool-tip offset in the last frame (mm)
    spindle: np.ndarray | None = None  # unit, last frame; default: direction of `tip`
    base_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    base_translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axis_rotations: np.ndarray | None = None  # (n, 3) small rotation vectors of the joint axes (rad)

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple(self.joints))
        tip = np.asarray(self.tip, dtype=float).reshape(3)
        object.__setattr__(self, "tip", tip)
        spindle = self.spindle if self.spindle is not None else tip
        object.__setattr__(self, "spindle", _unit(spindle, "spindle axis (or tool tip offset)"))
        r = np.asarray(self.base_rotation, dtype=float).reshape(3, 3)
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("base rotation must be a proper rotation matrix")
        object.__setattr__(self, "base_rotation", r)
        object.__setattr__(self, "base_translation", np.asarray(self.base_translation, dtype=float).reshape(3))
        rot = np.zeros((self.n, 3)) if self.axis_rotations is None else np.asarray(self.axis_rotations, float)
        object.__setattr__(self, "axis_rotations", rot.reshape(self.n, 3))

    # -- structure ---------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.joints)

    @property
    def kinds(self) -> list[str]:
        return [j.kind for j in self.joints]

    @property
    def n_full(self) -> int:
        """Real + virtual joints (14 for 3 prismatic + 1 revolute)."""
        return sum(1 + j.n_virtual for j in self.joints)

    def full_index(self) -> list[tuple[int, str]]:
        """(joint, label) for each entry of the full joint vector, D 9 order."""
        out = []
        for i, j in enumerate(self.joints):
            if j.kind == PRISMATIC:
                out += [(i, "q"), (i, "alpha"), (i, "beta"), (i, "gamma")]
            else:
                out += [(i, "q"), (i, "phi")]
        return out

    def real_columns(self) -> np.ndarray:
        """Positions of the real joints in the full vector."""
        cols, k = [], 0
        for j in self.joints:
            cols.append(k)
            k += 1 + j.n_virtual
        return np.asarray(cols)

    def true_axes(self) -> np.ndarray:
        """u*_j = Rot(delta_j) u_j, (n, 3)."""
        rots = rotvec_to_matrix(self.axis_rotations)
        return np.einsum("nij,nj->ni", rots, np.stack([j.axis for j in self.joints]))

    # -- geometric parameters ----------------------------------------------------------------
    def n_geometric(self) -> int:
        return 3 * self.n + 3 + 3 * self.n

    def geometric_vector(self) -> np.ndarray:
        """[o_1..o_n, c, delta_1..delta_n] (mm, mm, rad)."""
        return np.concatenate([np.concatenate([j.origin for j in self.joints]), self.tip,
                               self.axis_rotations.ravel()])

    def with_geometric_vector(self, g: np.ndarray) -> Chain:
        g = np.asarray(g, dtype=float)
        n = self.n
        joints = tuple(replace(j, origin=g[3 * i:3 * i + 3]) for i, j in enumerate(self.joints))
        return replace(self, joints=joints, tip=g[3 * n:3 * n + 3], spindle=self.spindle,
                       axis_rotations=g[3 * n + 3:].reshape(n, 3))

    def perturbed(self, d_origins=None, d_tip=None, d_axes=None) -> Chain:
        """Chain with additive length errors and small axis rotations (composed with existing ones)."""
        n = self.n
        dg = np.zeros(self.n_geometric())
        if d_origins is not None:
            dg[:3 * n] = np.asarray(d_origins, dtype=float).ravel()
        if d_tip is not None:
            dg[3 * n:3 * n + 3] = d_tip
        g = self.geometric_vector() + dg
        if d_axes is not None:
            # compose exactly: Rot(new) = Rot(d) Rot(old)
            old = rotvec_to_matrix(self.axis_rotations)
            new = rotvec_to_matrix(np.asarray(d_axes, dtype=float).reshape(n, 3)) @ old
            g[3 * n + 3:] = np.stack([matrix_to_rotvec(m) for m in new]).ravel()
        return self.with_geometric_vector(g)

    # -- forward kinematics ------------------------------------------------------------------
    def _virtual_axes(self, q: np.ndarray) -> np.ndarray:
        """u_phi of every revolute joint in its own frame (after its rotation), (P, n, 3)."""
        p_count = len(q)
        out = np.zeros((p_count, self.n, 3))
        if REVOLUTE not in self.kinds:
            return out
        fr = self._frames(q, None)
        s_world = fr["R_final"] @ self.spindle  # (P, 3)
        for i, j in enumerate(self.joints):
            if j.kind != REVOLUTE:
                continue
            u_w = fr["u_world"][:, i]
            cross = np.cross(u_w, s_world)
            norm = np.linalg.norm(cross, axis=1)
            if np.any(norm < 1e-9):
                raise ValueError(f"revolute joint {j.name or i + 1}: its axis is parallel to the spindle, "
                                 "so the axis of its virtual joint (perpendicular to both) is undefined")
            uphi_w = cross / norm[:, None]
            out[:, i] = np.einsum("pji,pj->pi", fr["R_after"][:, i], uphi_w)
        return out

    def _frames(self, q: np.ndarray, virtual: np.ndarray | None, uphi_local=None) -> dict:
        q = np.atleast_2d(np.asarray(q, dtype=float))
        p_count = len(q)
        if q.shape[1] != self.n:
            raise ValueError(f"need {self.n} joint values, got {q.shape[1]}")
        R = np.broadcast_to(self.base_rotation, (p_count, 3, 3)).copy()
        t = np.broadcast_to(self.base_translation, (p_count, 3)).copy()
        axes = self.true_axes()
        u_world = np.zeros((p_count, self.n, 3))
        pivot = np.zeros((p_count, self.n, 3))
        R_after = np.zeros((p_count, self.n, 3, 3))  # frame j after its motion, before virtual
        R_before = np.zeros((p_count, self.n, 3, 3))  # frame j-1 (where joint j's axis lives)
        k = 0
        for i, j in enumerate(self.joints):
            t = t + R @ j.origin
            R_before[:, i] = R
            u_w = R @ axes[i]
            u_world[:, i] = u_w
            if j.kind == PRISMATIC:
                t = t + q[:, i, None] * u_w
                R_after[:, i] = R
                pivot[:, i] = t
                if virtual is not None:
                    R = R @ rotvec_to_matrix(virtual[:, k + 1:k + 4])
                k += 4
            else:
                pivot[:, i] = t
                R = R @ axis_angle_matrix(axes[i], q[:, i])
                R_after[:, i] = R
                if virtual is not None:
                    R = R @ axis_angle_matrix(uphi_local[:, i], virtual[:, k + 1])
                k += 2
        tip = t + R @ self.tip
        return {"tip": tip, "R_final": R, "u_world": u_world, "pivot": pivot, "R_after": R_after,
                "R_before": R_before}

    def forward(self, q: np.ndarray, virtual: np.ndarray | None = None) -> np.ndarray:
        """Tip positions in image space (P, 3) for joint values q (P, n) (mm / rad).

        `virtual` (P, n_full): a full joint vector whose virtual entries are applied as rotations
        (its real entries are ignored: pass joint values in q)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if virtual is None:
            return self._frames(q, None)["tip"]
        virtual = np.atleast_2d(np.asarray(virtual, dtype=float))
        return self._frames(q, virtual, self._virtual_axes(q))["tip"]

    # -- Jacobians -----------------------------------------------------------------------------
    def full_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Linear-velocity Jacobian of the tip w.r.t. the full (real + virtual) joint vector,
        (P, 3, n_full), D 7, 8, 10 (analytic)."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        fr = self._frames(q, None)
        tip = fr["tip"]
        uphi = self._virtual_axes(q) if REVOLUTE in self.kinds else None
        cols = []
        for i, j in enumerate(self.joints):
            r = tip - fr["pivot"][:, i]
            u_w = fr["u_world"][:, i]
            if j.kind == PRISMATIC:
                cols.append(u_w)
                for a in range(3):
                    cols.append(np.cross(fr["R_after"][:, i][:, :, a], r))
            else:
                cols.append(np.cross(u_w, r))
                uphi_w = np.einsum("pij,pj->pi", fr["R_after"][:, i], uphi[:, i])
                cols.append(np.cross(uphi_w, r))
        return np.stack(cols, axis=2)

    def joint_jacobian(self, q: np.ndarray) -> np.ndarray:
        """d tip / d q for the real joints, (P, 3, n)."""
        return self.full_jacobian(q)[:, :, self.real_columns()]

    def compliance(self, q: np.ndarray, stiffness: np.ndarray, J: np.ndarray | None = None) -> np.ndarray:
        """C = J chi^-1 J^T (P, 3, 3) in mm/N for the full diagonal stiffness `stiffness` (n_full,)
        (N/mm for prismatic motion, N mm/rad for rotations; inf or 0 compliance = rigid). D 4, 11.
        `J`: `full_jacobian(q)` when the caller has it already."""
        k = np.asarray(stiffness, dtype=float)
        if k.shape != (self.n_full,):
            raise ValueError(f"need {self.n_full} stiffness values (real + virtual joints), got {k.shape}")
        if np.any(k <= 0):
            raise ValueError("stiffness values must be > 0 (use inf for a rigid direction)")
        inv = np.where(np.isinf(k), 0.0, 1.0 / k)
        J = self.full_jacobian(q) if J is None else J
        return (J * inv) @ np.swapaxes(J, 1, 2)

    def geometric_jacobian(self, q: np.ndarray) -> np.ndarray:
        """d tip / d [o_1..o_n, c, delta_1..delta_n] (P, 3, 6n+3), analytic.

        Lengths: the tip is linear in the link offsets and the tool tip (t += R o_j,
        tip = t + R_final c), so their columns are the frame rotations where each enters.
        Axis rotations (d composed on the left, Rot(d) Rot(delta_j): a small rotation of the current
        true axis u*, so du* = d x u*, in frame j-1 whose rotation is R_in):
          prismatic  t += q_j R_in u*            ->  d tip = -q_j [R_in u*]x R_in d
          revolute   R_in Rot(u*, q_j) w         ->  d tip = [r]x (R_after - R_in) d
        with r = tip - pivot (Rot(Rot(d) u, q) = Rot(d) Rot(u, q) Rot(d)^T to first order); at
        q_j = 0 a revolute tilt changes nothing. `geometric_jacobian_fd` is the check."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        n = self.n
        out = np.zeros((len(q), 3, self.n_geometric()))
        fr = self._frames(q, None)
        R_in = fr["R_before"]
        for i, j in enumerate(self.joints):
            # the offset o_j enters before joint j moves: in frame j-1
            out[:, :, 3 * i:3 * i + 3] = R_in[:, i]
            cols = slice(3 * n + 3 + 3 * i, 3 * n + 6 + 3 * i)
            if j.kind == PRISMATIC:
                out[:, :, cols] = -q[:, i, None, None] * (skew(fr["u_world"][:, i]) @ R_in[:, i])
            else:
                r = fr["tip"] - fr["pivot"][:, i]
                out[:, :, cols] = skew(r) @ (fr["R_after"][:, i] - R_in[:, i])
        out[:, :, 3 * n:3 * n + 3] = fr["R_final"]
        return out

    def geometric_jacobian_fd(self, q: np.ndarray, length_step: float = 1e-3,
                              angle_step: float = 1e-6) -> np.ndarray:
        """`geometric_jacobian` by central differences of `forward` (the test reference): lengths
        through the geometric vector, axis rotations composed exactly by `perturbed`."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        n = self.n
        out = np.zeros((len(q), 3, self.n_geometric()))
        g0 = self.geometric_vector()
        for a in range(3 * n + 3):
            gp, gm = g0.copy(), g0.copy()
            gp[a] += length_step
            gm[a] -= length_step
            out[:, :, a] = (self.with_geometric_vector(gp).forward(q)
                            - self.with_geometric_vector(gm).forward(q)) / (2 * length_step)
        for i in range(n):
            for c in range(3):
                d = np.zeros((n, 3))
                d[i, c] = angle_step
                out[:, :, 3 * n + 3 + 3 * i + c] = (self.perturbed(d_axes=d).forward(q)
                                                    - self.perturbed(d_axes=-d).forward(q)) / (2 * angle_step)
        return out

    # -- inverse kinematics ------------------------------------------------------------------
    def inverse(self, points: np.ndarray, rule: RedundancyRule, check: bool = True) -> np.ndarray:
        """Joint values (P, n) that place the tip at `points` (P, 3) (see module docstring); with
        `check` a point beyond a joint's limits is a ValueError naming it."""
        points = np.atleast_2d(np.asarray(points, dtype=float))
        if points.shape[1] != 3:
            raise ValueError("points must have shape (P, 3)")
        prism = [i for i, k in enumerate(self.kinds) if k == PRISMATIC]
        rev = [i for i, k in enumerate(self.kinds) if k == REVOLUTE]
        if len(prism) != 3:
            raise ValueError(f"inverse kinematics needs exactly 3 prismatic joints, the chain has {len(prism)}")
        P = len(points)
        q = np.zeros((P, self.n))
        q[:, rev] = rule.revolute_values(self, points, rev)
        # tip is affine in the prismatic values once the revolute ones are fixed
        base = self.forward(q)
        B = np.zeros((P, 3, 3))
        for c, i in enumerate(prism):
            qi = q.copy()
            qi[:, i] = 1.0
            B[:, :, c] = self.forward(qi) - base
        det = np.linalg.det(B)
        if np.any(np.abs(det) < 1e-9):
            bad = points[int(np.argmax(np.abs(det) < 1e-9))]
            raise ValueError(f"point ({bad[0]:.3f}, {bad[1]:.3f}, {bad[2]:.3f}) mm: the prismatic axes are "
                             "singular (not spanning 3-D) in this configuration")
        q[:, prism] = np.linalg.solve(B, (points - base)[:, :, None])[:, :, 0]
        if check:
            self.check_limits(q, points)
        return q

    def within_limits(self, q: np.ndarray) -> np.ndarray:
        """Bool (P, n): each joint value inside its limits."""
        ok = np.ones(q.shape, dtype=bool)
        for i, j in enumerate(self.joints):
            if j.limits is not None:
                ok[:, i] = (q[:, i] >= j.limits[0] - 1e-9) & (q[:, i] <= j.limits[1] + 1e-9)
        return ok

    def check_limits(self, q: np.ndarray, points: np.ndarray) -> None:
        for i, (j, bad) in enumerate(zip(self.joints, (~self.within_limits(q)).T, strict=True)):
            if np.any(bad):
                k, (lo, hi) = int(np.argmax(bad)), j.limits
                p = points[k]
                unit, f = ("mm", 1.0) if j.kind == PRISMATIC else ("deg", 180.0 / np.pi)
                raise ValueError(
                    f"point ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) mm is unreachable: joint "
                    f"{j.name or i + 1} needs {q[k, i] * f:.4g} {unit}, its limits are "
                    f"[{lo * f:.4g}, {hi * f:.4g}] {unit} ({int(bad.sum())} point(s) out of reach)")


@dataclass(frozen=True)
class RedundancyRule:
    """How the revolute (redundant) joints are set for a target point (see module docstring)."""

    rule: str = "fixed"  # fixed | spindle_direction | aim_from_point
    angles: tuple[float, ...] = (0.0,)  # rad, one per revolute joint (or one for all) for 'fixed'
    direction: np.ndarray | None = None  # image space, 'spindle_direction'
    point: np.ndarray | None = None  # image space, 'aim_from_point'

    def __post_init__(self):
        if self.rule not in ("fixed", "spindle_direction", "aim_from_point"):
            raise ValueError(f"unknown redundancy rule {self.rule!r}")
        if self.rule == "spindle_direction":
            if self.direction is None:
                raise ValueError("redundancy rule 'spindle_direction' needs a direction")
            object.__setattr__(self, "direction", _unit(self.direction, "redundancy direction"))
        if self.rule == "aim_from_point":
            if self.point is None:
                raise ValueError("redundancy rule 'aim_from_point' needs point_mm")
            object.__setattr__(self, "point", np.asarray(self.point, dtype=float).reshape(3))

    def revolute_values(self, chain: Chain, points: np.ndarray, rev: list[int]) -> np.ndarray:
        P = len(points)
        if not rev:
            return np.zeros((P, 0))
        if self.rule == "fixed":
            if len(self.angles) not in (1, len(rev)):
                raise ValueError(f"redundancy rule 'fixed' needs one angle or one per revolute joint "
                                 f"({len(rev)}), got {len(self.angles)}")
            ang = np.broadcast_to(np.asarray(self.angles, dtype=float), (len(rev),))
            return np.broadcast_to(ang, (P, len(rev))).copy()
        if len(rev) != 1:
            raise ValueError(f"redundancy rule '{self.rule}' needs exactly one revolute joint")
        if self.rule == "spindle_direction":
            d = np.broadcast_to(self.direction, (P, 3))
        else:
            d = points - self.point
            n = np.linalg.norm(d, axis=1, keepdims=True)
            if np.any(n < 1e-9):
                raise ValueError("a target coincides with the redundancy rule's approach point")
            d = d / n
        i = rev[0]
        fr = chain._frames(np.zeros((1, chain.n)), None)
        u = fr["u_world"][0, i]
        # spindle in world at q_i = 0: frames downstream of a single revolute joint do not rotate
        s0 = fr["R_final"][0] @ chain.spindle
        s_perp = s0 - (s0 @ u) * u
        w = np.cross(u, s0)
        a, b = d @ s_perp, d @ w
        fallback = float(np.broadcast_to(np.asarray(self.angles, dtype=float), (1,))[0])
        degenerate = np.hypot(a, b) < 1e-12
        return np.where(degenerate, fallback, np.arctan2(b, a))[:, None]
