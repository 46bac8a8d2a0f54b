"""Compliance of a bone-attached robot's positioning frame and bone screws (Dillon et al. 2016,
section 3.4.2, eqs. 14-15).

A 3-D space frame of 12-DOF Euler-Bernoulli beam elements (per node ux, uy, uz, rx, ry, rz; per
element E, G, A, Iy, Iz, J and local axes: x along the element, y from a reference vector,
z = x cross y). Units: mm, N, MPa (N/mm^2), N mm.

* Frame beams: aluminium members between frame nodes.
* Bone screws: each screw is a titanium beam (its own round section) from the frame's foot node
  along the screw direction, over its free length, to an interface node where it enters the bone.
* The screw-bone interface: a six-spring element between the interface node and the (fixed) bone,
  in the screw's axes: axial k_a (along the screw), lateral k_l (translation across it, both
  directions), bending k_b (tilting about the two cross axes: the rotational stiffness of the
  thread in the cortex) and torsional k_t (about the screw axis). These are the least known and the
  weakest parts of the attachment (Kobler et al., Med Eng Phys 2015, measured the anchors' axial
  and lateral behaviour in temporal bone; Dillon et al. 2016 fit a space-frame element to axial and
  torsional data).
* Per trial, each interface's stiffnesses are scaled by factors s drawn uniformly in
  `factor_range` (default [0.75, 1]; Dillon et al.: fixation in the operating room is weaker than
  in the laboratory): one factor per screw and kind - axial, lateral (k_l and k_b together: the
  same bone holds the thread against shear and tilt) and torsional - (`per_screw`), one per kind
  (`per_kind`) or one for all (`single`). The global stiffness is affine in s:
  K(s) = K_0 + sum_i s_i K_i.
* The robot base is rigid and sits on the mount node. A tip force f at p is carried to the mount as
  the wrench w = [f; r x f] (r = p - mount); the mount moves by d = [u; omega] = S(s) w, with
  S(s) the 6 x 6 mount block of K(s)^-1, and the tip, rigidly attached, by u + omega x r:
  Delta p_attach = A(r)^T S(s) A(r) f,  A(r) = [I; [r]x]   (symmetric, positive semidefinite).
* The robot's weight m g acts at its centre of mass; its component pushing into the skull is
  dropped (the legs' tips cannot move into the bone, eq. 14): with n the unit inward skull normal,
  f_w' = f_w - (f_w . n) n if f_w . n > 0, else f_w. Delta p = Delta p_robot + Delta p_attach (eq. 15).

Nothing is linearised in s: every trial's S(s) is solved exactly (`mount_compliances`, on the
frame statically condensed onto the mount and the interface nodes, the only places s acts), and
the engine applies it to every point of that trial (errormodels.base, the 'mount' term): weaker
screws in a trial deflect every point of that trial more. K(s) grows with s in the Loewner order, so
S(s) <= S(low, ..., low) for every draw (`envelope`): the bound the engine's culling uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import mount_transfer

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
    def rectangle(E: float, G: float, b: float, h: float) -> Section:
        """Solid b (local y) x h (local z) rectangle; J by the Saint-Venant series approximation."""
        a, c = max(b, h), min(b, h)
        beta = (1.0 / 3.0) * (1.0 - 0.63 * c / a + 0.052 * (c / a) ** 5)
        return Section(E, G, b * h, b * h ** 3 / 12.0, h * b ** 3 / 12.0, beta * a * c ** 3)

    @staticmethod
    def round(E: float, G: float, d: float) -> Section:
        i = np.pi * d ** 4 / 64.0
        return Section(E, G, np.pi * d ** 2 / 4.0, i, i, 2.0 * i)

    @staticmethod
    def tube(E: float, G: float, d_out: float, d_in: float) -> Section:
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
    """One bone screw and its screw-bone interface (nominal stiffnesses)."""

    node: int  # frame node the screw passes through (leg foot)
    direction: np.ndarray  # unit, into the bone
    free_length: float  # mm, foot to the screw-bone interface
    diameter: float  # mm (the screw's titanium section)
    E: float  # MPa (screw material)
    k_axial: float  # N/mm, interface, along the screw
    k_lateral: float  # N/mm, interface, across the screw (each cross direction)
    k_bending: float  # N mm/rad, interface, tilt about each cross axis
    k_torsion: float  # N mm/rad, interface, about the screw axis


KINDS = ("axial", "lateral", "torsion")     # factor kinds of one interface (lateral: k_l and k_b)


def interface_parts(screw: Screw) -> dict[str, np.ndarray]:
    """The interface's 6 x 6 stiffness (ux..rz of the interface node against the fixed bone) per
    factor kind, in global axes."""
    lam = element_axes(np.zeros(3), np.asarray(screw.direction, float))
    out = {}
    for kind, diag in (("axial", (screw.k_axial, 0, 0, 0, 0, 0)),
                       ("lateral", (0, screw.k_lateral, screw.k_lateral, 0, screw.k_bending, screw.k_bending)),
                       ("torsion", (0, 0, 0, screw.k_torsion, 0, 0))):
        k = np.zeros((6, 6))
        k[:3, :3] = lam.T @ np.diag(diag[:3]) @ lam
        k[3:, 3:] = lam.T @ np.diag(diag[3:]) @ lam
        out[kind] = k
    return out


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
    """Frame + screws + interfaces + mount: the compliance seen at the tool tip (module docstring)."""

    FACTOR_MODES = ("per_screw", "per_kind", "single")
    SOLVE_CHUNK = 8192                   # trials per batched solve (~50 MB of scratch for 3 screws)

    def __init__(self, nodes, beams: list[Beam], mount_node: int, screws: list[Screw],
                 factor_range=(0.75, 1.0), factor_mode: str = "per_screw",
                 robot_mass_kg: float = 0.0, gravity_direction=(0.0, 0.0, -1.0),
                 skull_inward_normal=(0.0, 0.0, -1.0), robot_com=None):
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
        self.factor_range = (float(lo), float(hi))
        self.factor_mode = factor_mode
        self.mount_node = int(mount_node)
        self.mount = nodes[mount_node].copy()
        self.screws = screws
        tips = []
        for s in screws:
            if not (0 <= s.node < n_frame):
                raise ValueError(f"screw node {s.node} is not a node")
            d = np.asarray(s.direction, float)
            tips.append(nodes[s.node] + s.free_length * d / np.linalg.norm(d))
        all_nodes = np.vstack([nodes, np.asarray(tips)])
        self.interface_nodes = list(range(n_frame, n_frame + len(screws)))
        self.frame = SpaceFrame(all_nodes, fixed=[])     # the interfaces hold it to the bone
        for b in beams:
            i, j = b.nodes
            for v in (i, j):
                if not (0 <= v < n_frame):
                    raise ValueError(f"beam node {v} is not a node")
            L = np.linalg.norm(nodes[j] - nodes[i])
            self.frame.add(i, j, self.frame.element_matrix(i, j, local_stiffness(L, b.section), b.ref))
        for s, j in zip(screws, self.interface_nodes, strict=True):
            sec = Section.round(s.E, s.E / 2.6, s.diameter)      # Ti-6Al-4V: G = E / 2.6
            self.frame.add(s.node, j, self.frame.element_matrix(s.node, j, local_stiffness(s.free_length, sec)))
        self._K0 = self.frame.assemble()
        # interface springs per screw and kind (6 x 6 at the interface node)
        self._springs = np.stack([[interface_parts(s)[k] for k in KINDS] for s in screws])  # (n, 3, 6, 6)
        self._condense()
        # weight
        self.robot_mass_kg = float(robot_mass_kg)
        g = np.asarray(gravity_direction, float)
        n = np.asarray(skull_inward_normal, float)
        self.gravity_direction = g / np.linalg.norm(g)
        self.skull_inward_normal = n / np.linalg.norm(n)
        self.robot_com = self.mount.copy() if robot_com is None else np.asarray(robot_com, float).reshape(3)

    def _condense(self) -> None:
        """K_0 condensed onto the mount and interface DOFs (b), the only DOFs the factors and the
        loads touch: K_c = K_bb - K_bi K_ii^-1 K_ib (exact static condensation)."""
        keep = [self.mount_node] + self.interface_nodes
        b = np.concatenate([6 * k + np.arange(6) for k in keep])
        i = np.setdiff1d(np.arange(self.frame.n_dof), b)
        K = self._K0
        if not len(i):
            self._Kc0 = K[np.ix_(b, b)].copy()
            return
        Kii = K[np.ix_(i, i)]
        try:
            X = np.linalg.solve(Kii, K[np.ix_(i, b)])
        except np.linalg.LinAlgError:
            raise ValueError("the attachment frame is a mechanism (singular stiffness): check that every "
                             "node is connected to the mount or a screw") from None
        if np.linalg.cond(Kii) > 1e14:
            raise ValueError("the attachment frame is (nearly) a mechanism: singular stiffness")
        self._Kc0 = K[np.ix_(b, b)] - K[np.ix_(b, i)] @ X
        self._Kc0 = 0.5 * (self._Kc0 + self._Kc0.T)

    # -- factors -----------------------------------------------------------------------------
    @property
    def n_factors(self) -> int:
        return {"per_screw": len(KINDS) * len(self.screws), "per_kind": len(KINDS), "single": 1}[self.factor_mode]

    def expand(self, factors: np.ndarray) -> np.ndarray:
        """Per-screw factors (..., n_screws, 3: axial, lateral, torsion) from drawn factors (..., n_f)."""
        f = np.asarray(factors, dtype=float)
        if f.shape[-1] != self.n_factors:
            raise ValueError(f"need {self.n_factors} stiffness factors")
        ns, lead = len(self.screws), f.shape[:-1]
        if self.factor_mode == "per_screw":
            return f.reshape(*lead, ns, len(KINDS))
        return np.broadcast_to(f[..., None, :], (*lead, ns, len(KINDS))).copy()   # per kind / single

    def draw_factors(self, rng: np.random.Generator, n_trials: int) -> np.ndarray:
        lo, hi = self.factor_range
        return rng.uniform(lo, hi, (n_trials, self.n_factors))

    def stiffness(self, factors) -> np.ndarray:
        """The full K(s) (every DOF, the bone springs on the interface nodes)."""
        s = self.expand(factors)
        K = self._K0.copy()
        for k, j in enumerate(self.interface_nodes):
            K[6 * j:6 * j + 6, 6 * j:6 * j + 6] += np.einsum("c,cij->ij", s[k], self._springs[k])
        return K

    # -- mount compliance ----------------------------------------------------------------------
    def mount_compliances(self, factors) -> np.ndarray:
        """S(s) (T, 6, 6): mount displacement/rotation [u; omega] (mm, rad) per mount wrench
        [F; M] (N, N mm), exactly for each row of factors (T, n_f). A stream asks twice for the
        same factors (the weight's motion, then the kernel's compliances): the last answer is
        kept and returned for equal factors (a copy; the same numbers)."""
        f = np.atleast_2d(np.asarray(factors, dtype=float))
        last = getattr(self, "_last_compliances", None)
        if last is not None and last[0].shape == f.shape and np.array_equal(last[0], f):
            return last[1].copy()
        out = self._solve_compliances(f)
        if len(f) > 1:
            self._last_compliances = (f.copy(), out.copy())
        return out

    def _solve_compliances(self, f: np.ndarray) -> np.ndarray:
        out = np.empty((len(f), 6, 6))
        for a in range(0, len(f), self.SOLVE_CHUNK):              # bounded scratch for long streams
            s = self.expand(f[a:a + self.SOLVE_CHUNK])                 # (T, n, 3)
            T = len(s)
            K = np.broadcast_to(self._Kc0, (T,) + self._Kc0.shape).copy()
            for k in range(len(self.screws)):
                o = 6 * (k + 1)
                K[:, o:o + 6, o:o + 6] += np.einsum("tc,cij->tij", s[:, k], self._springs[k])
            E = np.zeros((T, K.shape[1], 6))
            E[:, np.arange(6), np.arange(6)] = 1.0
            S = np.linalg.solve(K, E)[:, :6, :]
            out[a:a + T] = 0.5 * (S + np.swapaxes(S, 1, 2))
        return out

    def mount_compliance(self, factors) -> np.ndarray:
        return self.mount_compliances(np.asarray(factors, float).reshape(1, -1))[0]

    def envelope(self) -> np.ndarray:
        """S at every factor's low end: >= S(s) of every draw in the Loewner order (K grows with s).
        Computed once (the attachment does not change after construction)."""
        if getattr(self, "_envelope", None) is None:
            self._envelope = self.mount_compliance(np.full(self.n_factors, self.factor_range[0]))
        return self._envelope.copy()

    # -- loads and tip -----------------------------------------------------------------------
    def transfer(self, points: np.ndarray) -> np.ndarray:
        """A(r) (P, 6, 3): the mount wrench [f; r x f] of a unit tip force at each point."""
        return mount_transfer(np.atleast_2d(np.asarray(points, float)) - self.mount)

    def tip_compliance(self, points: np.ndarray, factors) -> np.ndarray:
        """A^T S(s) A (P, 3, 3), mm/N, for one set of factors."""
        S = self.mount_compliance(factors)
        A = self.transfer(points)
        return np.einsum("pki,kl,plj->pij", A, S, A)

    def weight_force(self) -> np.ndarray:
        """f_w' (N): m g with its component into the skull dropped (eq. 14)."""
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

    def weight_motions(self, factors) -> np.ndarray:
        """The mount's motion under the weight, S(s) w (T, 6), per row of factors."""
        return np.einsum("tij,j->ti", self.mount_compliances(factors), self.weight_wrench())

    def weight_displacement(self, points, factors) -> np.ndarray:
        """Exact tip displacement (P, 3) from the weight for one set of factors."""
        return self.tip_from_mount(points, self.mount_compliance(factors) @ self.weight_wrench())
