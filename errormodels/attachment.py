"""Compliance of a bone-attached robot's positioning frame and bone screws (D 3.4.2, D 14, 15).

A 3-D space frame of 12-DOF Euler-Bernoulli beam elements (per node ux, uy, uz, rx, ry, rz; per
element E, G, A, Iy, Iz, J and local axes: x along the element, y from a reference vector,
z = x cross y). Units: mm, N, MPa (N/mm^2), N mm.

* Frame beams: aluminium members between frame nodes.
* Bone screws: one element per screw from the frame's foot node along the screw direction
  (into the bone) to a bone node that is fixed (all 6 DOF). As in D ("a three-dimensional space
  frame element is fit to this data"), the element's axial term EA/L is the measured screw-in-bone
  axial stiffness k_a (N/mm) and its torsional term GJ/L the measured torsional stiffness k_t
  (N mm/rad, about the screw axis); bending comes from the screw's own section (E, diameter,
  free length).
* Per trial, the screws' axial and torsional stiffnesses are scaled by factors s drawn uniformly in
  [0.75, 1] (D: imperfect fixation in the OR). The global stiffness is affine in s:
  K(s) = K_0 + sum_i s_i K_i.
* The robot base is rigid and sits on the mount node. A tip force f at p is carried to the mount as
  the wrench w = [f; r x f] (r = p - mount); the mount moves by d = [u; omega] = S(s) w, with
  S(s) the 6 x 6 mount block of K(s)^-1, and the tip, rigidly attached, by u + omega x r:
  Delta p_attach = A(r)^T S(s) A(r) f,  A(r) = [I; [r]x]   (symmetric, positive semidefinite).
* The robot's weight m g acts at its centre of mass; its component pushing into the skull is
  dropped (the legs' tips cannot move into the bone, D 14): with n the unit inward skull normal,
  f_w' = f_w - (f_w . n) n if f_w . n > 0, else f_w. Delta p = Delta p_robot + Delta p_attach (D 15).

How it enters the linear base form (see `errormodels.robot`): the exact model is
Delta p = A^T S(s) A (f + weight wrench). The per-trial factors s are shared; the force direction
is per point. It is linearised about s_bar (the mean of the draw, or the weakest 0.75 when
`linearise_at: weakest`, a conservative choice):
  weight part  A^T [S_mean + sum_i dS/ds_i (s_i - s_bar)] w_weight: shared, G columns (one
               column for the constant term with theta = 1, one per factor with theta = s_i - s_bar);
  force part   A^T S_mean A f: a per-point 'sphere' term,
with s_bar the mean of the draw (0.875) and S_mean = S(s_bar) + 1/2 sum_i var(s_i) d2S/ds_i^2 the
mean compliance over the draws to second order (S is convex in s). `linearise_at: weakest` uses
S(0.75, ..., 0.75) for the force term instead (an upper bound: conservative).
The dropped remainder is the bilinear term A^T (S(s) - S_mean) A f (stiffness variation times
force direction, which the form G theta + L xi cannot hold) plus the curvature of S in s; both are
measured by the tests (about 1 % of the attachment's force deflection with independent screws).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kinematics import skew

GRAVITY = 9.80665  # m/s^2


@dataclass(frozen=True)
class Section:
    """Beam section and material. E, G in MPa; A mm^2; Iy, Iz (about local y, z) and J mm^4."""

    E: float
    G: float
    A: float
    Iy: float
    Iz: float
    J: float

    @staticmethod
    def rectangle(E: float, G: float, b: float, h: float) -> "Section":
        """Solid b (local y) x h (local z) rectangle; J by the Saint-Venant series approximation."""
        a, c = max(b, h), min(b, h)
        beta = (1.0 / 3.0) * (1.0 - 0.63 * c / a + 0.052 * (c / a) ** 5)
        return Section(E, G, b * h, b * h ** 3 / 12.0, h * b ** 3 / 12.0, beta * a * c ** 3)

    @staticmethod
    def round(E: float, G: float, d: float) -> "Section":
        i = np.pi * d ** 4 / 64.0
        return Section(E, G, np.pi * d ** 2 / 4.0, i, i, 2.0 * i)

    @staticmethod
    def tube(E: float, G: float, d_out: float, d_in: float) -> "Section":
        i = np.pi * (d_out ** 4 - d_in ** 4) / 64.0
        return Section(E, G, np.pi * (d_out ** 2 - d_in ** 2) / 4.0, i, i, 2.0 * i)


def local_stiffness_parts(L: float, sec: Section) -> dict[str, np.ndarray]:
    """The 12 x 12 local Euler-Bernoulli stiffness split into axial, torsion and bending parts."""
    if L <= 0:
        raise ValueError("beam element of zero length")
    E, G = sec.E, sec.G
    ax = np.zeros((12, 12))
    k = E * sec.A / L
    ax[0, 0] = ax[6, 6] = k
    ax[0, 6] = ax[6, 0] = -k
    tor = np.zeros((12, 12))
    k = G * sec.J / L
    tor[3, 3] = tor[9, 9] = k
    tor[3, 9] = tor[9, 3] = -k
    b = np.zeros((12, 12))
    # x-y plane (uy, rz): Iz
    ez = E * sec.Iz
    b[1, 1] = b[7, 7] = 12 * ez / L ** 3
    b[1, 7] = -12 * ez / L ** 3
    b[1, 5] = b[1, 11] = 6 * ez / L ** 2
    b[5, 7] = b[7, 11] = -6 * ez / L ** 2
    b[5, 5] = b[11, 11] = 4 * ez / L
    b[5, 11] = 2 * ez / L
    # x-z plane (uz, ry): Iy
    ey = E * sec.Iy
    b[2, 2] = b[8, 8] = 12 * ey / L ** 3
    b[2, 8] = -12 * ey / L ** 3
    b[2, 4] = b[2, 10] = -6 * ey / L ** 2
    b[4, 8] = b[8, 10] = 6 * ey / L ** 2
    b[4, 4] = b[10, 10] = 4 * ey / L
    b[4, 10] = 2 * ey / L
    b = np.triu(b) + np.triu(b, 1).T
    return {"axial": ax, "torsion": tor, "bending": b}


def local_stiffness(L: float, sec: Section) -> np.ndarray:
    parts = local_stiffness_parts(L, sec)
    return parts["axial"] + parts["torsion"] + parts["bending"]


def element_axes(p0, p1, ref=None) -> np.ndarray:
    """Direction cosines (3 x 3, rows = local x, y, z in global coordinates). Local y is the
    component of `ref` perpendicular to the element (default global z, or global y when the
    element is along z)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    x = p1 - p0
    L = np.linalg.norm(x)
    if L < 1e-12:
        raise ValueError("beam element of zero length")
    x = x / L
    if ref is None:
        ref = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    ref = np.asarray(ref, float)
    y = ref - (ref @ x) * x
    ny = np.linalg.norm(y)
    if ny < 1e-9:
        raise ValueError("the local-y reference of a beam is parallel to the beam")
    y = y / ny
    z = np.cross(x, y)
    return np.stack([x, y, z])


def to_global(k_local: np.ndarray, lam: np.ndarray) -> np.ndarray:
    T = np.zeros((12, 12))
    for b in range(4):
        T[3 * b:3 * b + 3, 3 * b:3 * b + 3] = lam
    return T.T @ k_local @ T


@dataclass(frozen=True)
class Beam:
    nodes: tuple[int, int]
    section: Section
    ref: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Screw:
    node: int  # frame node the screw passes through (leg foot)
    direction: np.ndarray  # unit, into the bone
    free_length: float  # mm, foot to the bone node
    diameter: float  # mm (bending section)
    E: float  # MPa (screw material)
    k_axial: float  # N/mm, screw-in-bone, nominal
    k_torsion: float  # N mm/rad, about the screw axis, nominal


class SpaceFrame:
    """Nodes, elements, fixed nodes; assembles K and solves for displacements."""

    def __init__(self, nodes: np.ndarray, fixed: list[int]):
        self.nodes = np.asarray(nodes, dtype=float).reshape(-1, 3)
        self.fixed = sorted(set(int(i) for i in fixed))
        self.n_dof = 6 * len(self.nodes)
        fixed_dofs = {6 * i + c for i in self.fixed for c in range(6)}
        self.free = np.asarray([d for d in range(self.n_dof) if d not in fixed_dofs], dtype=int)
        self._elements: list[tuple[int, int, np.ndarray]] = []

    def element_matrix(self, i: int, j: int, k_local: np.ndarray, ref=None) -> np.ndarray:
        lam = element_axes(self.nodes[i], self.nodes[j], ref)
        return to_global(k_local, lam)

    def add(self, i: int, j: int, k_global: np.ndarray) -> None:
        self._elements.append((i, j, k_global))

    def scatter(self, i: int, j: int, k_global: np.ndarray) -> np.ndarray:
        K = np.zeros((self.n_dof, self.n_dof))
        idx = np.r_[6 * i:6 * i + 6, 6 * j:6 * j + 6]
        K[np.ix_(idx, idx)] += k_global
        return K

    def assemble(self) -> np.ndarray:
        K = np.zeros((self.n_dof, self.n_dof))
        for i, j, kg in self._elements:
            idx = np.r_[6 * i:6 * i + 6, 6 * j:6 * j + 6]
            K[np.ix_(idx, idx)] += kg
        return K

    def solve(self, K: np.ndarray, loads: np.ndarray) -> np.ndarray:
        """Displacements (n_dof, k) for nodal loads (n_dof, k) with the fixed nodes clamped."""
        loads = np.asarray(loads, dtype=float).reshape(self.n_dof, -1)
        Kff = K[np.ix_(self.free, self.free)]
        out = np.zeros_like(loads)
        try:
            out[self.free] = np.linalg.solve(Kff, loads[self.free])
        except np.linalg.LinAlgError:
            raise ValueError("the attachment frame is a mechanism (singular stiffness): check that "
                             "the screws hold it and every node is connected") from None
        if np.linalg.cond(Kff) > 1e14:
            raise ValueError("the attachment frame is (nearly) a mechanism: singular stiffness")
        return out


class Attachment:
    """Frame + screws + mount: the compliance seen at the tool tip (see module docstring)."""

    FACTOR_MODES = ("per_screw", "per_kind", "single")

    def __init__(self, nodes, beams: list[Beam], mount_node: int, screws: list[Screw],
                 factor_range=(0.75, 1.0), factor_mode: str = "per_screw",
                 robot_mass_kg: float = 0.0, gravity_direction=(0.0, 0.0, -1.0),
                 skull_inward_normal=(0.0, 0.0, -1.0), robot_com=None, linearise_at: str = "mean"):
        nodes = np.asarray(nodes, dtype=float).reshape(-1, 3)
        n_frame = len(nodes)
        if not (0 <= mount_node < n_frame):
            raise ValueError(f"mount_node {mount_node} is not a node (0..{n_frame - 1})")
        if not screws:
            raise ValueError("the attachment needs at least one bone screw")
        lo, hi = factor_range
        if not (0 < lo <= hi):
            raise ValueError("stiffness factor range must satisfy 0 < low <= high")
        if factor_mode not in self.FACTOR_MODES:
            raise ValueError(f"factor_mode must be one of {self.FACTOR_MODES}")
        if linearise_at not in ("mean", "weakest"):
            raise ValueError("linearise_at must be 'mean' or 'weakest'")
        self.factor_range = (float(lo), float(hi))
        self.factor_mode = factor_mode
        self.mount_node = int(mount_node)
        self.mount = nodes[mount_node].copy()
        self.screws = screws
        bone = []
        for s in screws:
            if not (0 <= s.node < n_frame):
                raise ValueError(f"screw node {s.node} is not a node")
            d = np.asarray(s.direction, float)
            d = d / np.linalg.norm(d)
            bone.append(nodes[s.node] + s.free_length * d)
        all_nodes = np.vstack([nodes, np.asarray(bone)])
        self.frame = SpaceFrame(all_nodes, fixed=list(range(n_frame, n_frame + len(screws))))
        for b in beams:
            i, j = b.nodes
            for v in (i, j):
                if not (0 <= v < n_frame):
                    raise ValueError(f"beam node {v} is not a node")
            L = np.linalg.norm(nodes[j] - nodes[i])
            self.frame.add(i, j, self.frame.element_matrix(i, j, local_stiffness(L, b.section), b.ref))
        K0 = self.frame.assemble()
        # screws: bending part fixed, axial / torsion parts scaled per trial
        self._K_axial, self._K_torsion = [], []
        for k, s in enumerate(screws):
            i, j = s.node, n_frame + k
            L = s.free_length
            sec = Section.round(s.E, s.E / 2.6, s.diameter)
            # axial EA/L := k_axial, torsional GJ/L := k_torsion
            sec = Section(sec.E, sec.G, s.k_axial * L / sec.E, sec.Iy, sec.Iz, s.k_torsion * L / sec.G)
            parts = local_stiffness_parts(L, sec)
            lam = element_axes(all_nodes[i], all_nodes[j])
            K0 = K0 + self.frame.scatter(i, j, to_global(parts["bending"], lam))
            self._K_axial.append(self.frame.scatter(i, j, to_global(parts["axial"], lam)))
            self._K_torsion.append(self.frame.scatter(i, j, to_global(parts["torsion"], lam)))
        self._K0 = K0
        # weight
        self.robot_mass_kg = float(robot_mass_kg)
        g = np.asarray(gravity_direction, float)
        n = np.asarray(skull_inward_normal, float)
        self.gravity_direction = g / np.linalg.norm(g)
        self.skull_inward_normal = n / np.linalg.norm(n)
        self.robot_com = self.mount.copy() if robot_com is None else np.asarray(robot_com, float).reshape(3)
        self.linearise_at = linearise_at
        self._cache: dict[tuple, np.ndarray] = {}

    # -- factors -----------------------------------------------------------------------------
    @property
    def n_factors(self) -> int:
        return {"per_screw": 2 * len(self.screws), "per_kind": 2, "single": 1}[self.factor_mode]

    def expand(self, factors: np.ndarray) -> np.ndarray:
        """Per-screw (axial, torsion) factors (n_screws, 2) from the drawn factor vector."""
        f = np.asarray(factors, dtype=float).ravel()
        if f.size != self.n_factors:
            raise ValueError(f"need {self.n_factors} stiffness factors")
        ns = len(self.screws)
        if self.factor_mode == "per_screw":
            return f.reshape(ns, 2)
        if self.factor_mode == "per_kind":
            return np.broadcast_to(f, (ns, 2)).copy()
        return np.full((ns, 2), f[0])

    def draw_factors(self, rng: np.random.Generator, n_trials: int) -> np.ndarray:
        lo, hi = self.factor_range
        return rng.uniform(lo, hi, (n_trials, self.n_factors))

    @property
    def nominal_factors(self) -> np.ndarray:
        """s_bar, the mean of the draw: theta = s - s_bar is zero-mean."""
        lo, hi = self.factor_range
        return np.full(self.n_factors, 0.5 * (lo + hi))

    @property
    def factor_variance(self) -> float:
        lo, hi = self.factor_range
        return (hi - lo) ** 2 / 12.0

    def stiffness(self, factors) -> np.ndarray:
        s = self.expand(factors)
        K = self._K0.copy()
        for k in range(len(self.screws)):
            K += s[k, 0] * self._K_axial[k] + s[k, 1] * self._K_torsion[k]
        return K

    def stiffness_derivative(self, index: int) -> np.ndarray:
        """dK / d factor[index] (K is affine in the factors)."""
        e = np.zeros(self.n_factors)
        e[index] = 1.0
        return self.stiffness(e) - self.stiffness(np.zeros(self.n_factors))

    # -- mount compliance ----------------------------------------------------------------------
    def _mount_solution(self, factors) -> np.ndarray:
        key = tuple(np.round(np.asarray(factors, float).ravel(), 15))
        if key not in self._cache:
            E = np.zeros((self.frame.n_dof, 6))
            E[6 * self.mount_node + np.arange(6), np.arange(6)] = 1.0
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = self.frame.solve(self.stiffness(factors), E)
        return self._cache[key]

    def mount_compliance(self, factors) -> np.ndarray:
        """S(s): mount displacement/rotation [u; omega] (mm, rad) per mount wrench [F; M] (N, N mm)."""
        X = self._mount_solution(factors)
        S = X[6 * self.mount_node + np.arange(6)]
        return 0.5 * (S + S.T)

    def mount_compliance_derivatives(self, factors) -> np.ndarray:
        """dS/ds_i (n_factors, 6, 6) = -X^T dK_i X, X = K^-1 E_mount."""
        X = self._mount_solution(factors)
        return np.stack([-X.T @ self.stiffness_derivative(i) @ X for i in range(self.n_factors)])

    def mean_mount_compliance(self) -> np.ndarray:
        """E_s[S(s)] to second order: S(s_bar) + 1/2 sum_i var(s_i) d2S/ds_i^2, with
        d2S/ds_i^2 = 2 X^T dK_i K^-1 dK_i X (the compliance is convex in the stiffness factors, so
        S(s_bar) alone would be biased low)."""
        s0 = self.nominal_factors
        if "mean" not in self._cache:
            X = self._mount_solution(s0)
            K = self.stiffness(s0)
            S = self.mount_compliance(s0)
            for i in range(self.n_factors):
                dKX = self.stiffness_derivative(i) @ X
                S = S + self.factor_variance * (dKX.T @ self.frame.solve(K, dKX))
            self._cache["mean"] = 0.5 * (S + S.T)
        return self._cache["mean"]

    def force_mount_compliance(self) -> np.ndarray:
        """The S used for the per-point force term: the mean compliance, or the weakest screws'
        (all factors at the low end of the range) for `linearise_at: weakest` (conservative)."""
        if self.linearise_at == "weakest":
            return self.mount_compliance(np.full(self.n_factors, self.factor_range[0]))
        return self.mean_mount_compliance()

    # -- loads and tip -----------------------------------------------------------------------
    def transfer(self, points: np.ndarray) -> np.ndarray:
        """A(r) (P, 6, 3): the mount wrench [f; r x f] of a unit tip force at each point."""
        r = np.atleast_2d(np.asarray(points, float)) - self.mount
        A = np.zeros((len(r), 6, 3))
        A[:, :3, :] = np.eye(3)
        A[:, 3:, :] = skew(r)
        return A

    def tip_compliance(self, points: np.ndarray, factors=None) -> np.ndarray:
        """A^T S(s) A (P, 3, 3), mm/N; without factors the force-term compliance
        (`force_mount_compliance`)."""
        S = self.force_mount_compliance() if factors is None else self.mount_compliance(factors)
        A = self.transfer(points)
        return np.einsum("pki,kl,plj->pij", A, S, A)

    def weight_force(self) -> np.ndarray:
        """f_w' (N): m g with its component into the skull dropped (D 14)."""
        fw = self.robot_mass_kg * GRAVITY * self.gravity_direction
        n = self.skull_inward_normal
        into = fw @ n
        return fw - into * n if into > 0 else fw

    def weight_wrench(self) -> np.ndarray:
        f = self.weight_force()
        return np.concatenate([f, np.cross(self.robot_com - self.mount, f)])

    def tip_from_mount(self, points: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Tip displacement u + omega x r for mount motions d (..., 6) -> (P, 3) or (T, P, 3)."""
        A = self.transfer(points)
        d = np.asarray(d, float)
        if d.ndim == 1:
            return np.einsum("pki,k->pi", A, d)
        return np.einsum("pki,tk->tpi", A, d)

    def weight_displacement(self, points, factors) -> np.ndarray:
        """Exact tip displacement (P, 3) from the weight for the factors."""
        return self.tip_from_mount(points, self.mount_compliance(factors) @ self.weight_wrench())

    def weight_sensitivity(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Linearised weight displacement: constant part (P, 3) (the mean over the draws, to second
        order) and per-factor columns (P, 3, n_f) for theta = s - s_bar."""
        s0 = self.nominal_factors
        w = self.weight_wrench()
        const = self.tip_from_mount(points, self.mean_mount_compliance() @ w)
        dS = self.mount_compliance_derivatives(s0)
        cols = np.stack([self.tip_from_mount(points, dS[i] @ w) for i in range(self.n_factors)], axis=2)
        return const, cols
