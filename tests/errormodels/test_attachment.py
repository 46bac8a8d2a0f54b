"""Space-frame FE of the skull attachment: beam element closed forms, screws, weight, linearisation."""


import numpy as np
import pytest

from errormodels.attachment import Attachment, Screw, Section, SpaceFrame, element_axes, local_stiffness, to_global
from errormodels.base import SourceContext
from errormodels.robot import Robot, RobotConfig
from errormodels.robot_config import AttachmentConfig
from tests.synth import preset_source

SEC = Section(E=69000.0, G=26000.0, A=48.0, Iy=256.0, Iz=576.0, J=600.0)


def cantilever(direction, ref, L=60.0, sec=SEC):
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    nodes = np.array([[1.0, -2.0, 3.0], [1.0, -2.0, 3.0] + L * d])
    fr = SpaceFrame(nodes, fixed=[0])
    fr.add(0, 1, fr.element_matrix(0, 1, local_stiffness(L, sec), ref))
    lam = element_axes(nodes[0], nodes[1], ref)
    return fr, lam


def tip_response(fr, force=None, moment=None):
    load = np.zeros(12)
    load[6:9] = np.zeros(3) if force is None else force
    load[9:12] = np.zeros(3) if moment is None else moment
    u = fr.solve(fr.assemble(), load)[:, 0]
    return u[6:9], u[9:12]


@pytest.mark.parametrize("direction,ref", [([1, 0, 0], None), ([0.3, -0.5, 0.8], [1.0, 0.2, 0.0]),
                                           ([0, 0, 1], None)])
def test_cantilever_closed_forms(direction, ref):
    L, F, T = 60.0, 7.0, 250.0
    fr, lam = cantilever(direction, ref, L)
    x, y, z = lam
    E, G = SEC.E, SEC.G
    # tip force along local y bends about local z: F L^3 / (3 E Iz), end slope F L^2 / (2 E Iz)
    u, r = tip_response(fr, force=F * y)
    want = F * L ** 3 / (3 * E * SEC.Iz)
    assert abs(u @ y - want) / want < 1e-9
    assert abs(r @ z - F * L ** 2 / (2 * E * SEC.Iz)) / (F * L ** 2 / (2 * E * SEC.Iz)) < 1e-9
    assert abs(u @ x) < 1e-12 * want and abs(u @ z) < 1e-12 * want
    # along local z bends about local y: F L^3 / (3 E Iy)
    u, _ = tip_response(fr, force=F * z)
    want = F * L ** 3 / (3 * E * SEC.Iy)
    assert abs(u @ z - want) / want < 1e-9
    # torsion T L / (G J)
    _, r = tip_response(fr, moment=T * x)
    want = T * L / (G * SEC.J)
    assert abs(r @ x - want) / want < 1e-9
    # axial F L / (E A)
    u, _ = tip_response(fr, force=F * x)
    want = F * L / (E * SEC.A)
    assert abs(u @ x - want) / want < 1e-9


def test_element_rigid_body_modes_and_symmetry():
    p0, p1 = np.array([0.0, 0.0, 0.0]), np.array([10.0, 20.0, -5.0])
    K = to_global(local_stiffness(np.linalg.norm(p1 - p0), SEC), element_axes(p0, p1))
    assert np.allclose(K, K.T, atol=1e-9 * np.abs(K).max())
    for c in range(3):  # translations
        d = np.zeros(12)
        d[c] = d[6 + c] = 1.0
        assert np.abs(K @ d).max() < 1e-9 * np.abs(K).max()
    for w in np.eye(3):  # small rotations: u = w x p, theta = w at both nodes
        d = np.concatenate([np.cross(w, p0), w, np.cross(w, p1), w])
        assert np.abs(K @ d).max() < 1e-8 * np.abs(K).max()
    assert np.linalg.eigvalsh(K).min() > -1e-8 * np.abs(K).max()


K_A, K_L, K_B, K_T = 800.0, 300.0, 2000.0, 500.0


def single_screw(L=5.0, d=2.0, E=110000.0, mode="per_screw", direction=(0.0, 0.0, -1.0)):
    screw = Screw(0, np.asarray(direction, float), L, d, E, K_A, K_L, K_B, K_T)
    return Attachment([[0.0, 0.0, 0.0]], [], 0, [screw], factor_mode=mode)


def test_single_screw_interface_closed_forms_and_scaling():
    """One screw on the mount: springs in series with the titanium screw. Axial L/EA + 1/k_a,
    lateral L^3/3EI + 1/k_l + L^2/k_b (the foot's shear moves the interface and tilts it by F L / k_b),
    torsion L/GJ + 1/k_t; each interface term scaled by its own factor."""
    L, d, E = 5.0, 2.0, 110000.0
    att = single_screw(L, d, E)
    A, I, G = np.pi * d ** 2 / 4, np.pi * d ** 4 / 64, E / 2.6  # noqa: E741 - the second moment's name
    for s_a, s_l, s_t in [(1.0, 1.0, 1.0), (0.75, 0.9, 0.8), (0.8, 0.75, 1.0)]:
        S = att.mount_compliance([s_a, s_l, s_t])
        axial = L / (E * A) + 1 / (s_a * K_A)
        lateral = L ** 3 / (3 * E * I) + 1 / (s_l * K_L) + L ** 2 / (s_l * K_B)
        torsion = L / (G * 2 * I) + 1 / (s_t * K_T)
        assert S[2, 2] == pytest.approx(axial, rel=1e-12)
        assert S[0, 0] == pytest.approx(lateral, rel=1e-12) and S[1, 1] == pytest.approx(lateral, rel=1e-12)
        assert S[5, 5] == pytest.approx(torsion, rel=1e-12)
        # tilt under a moment at the foot: L / EI + 1 / k_b
        assert S[3, 3] == pytest.approx(L / (E * I) + 1 / (s_l * K_B), rel=1e-12)
    # the interface dominates the lateral compliance: the screw's own bending is a few per cent
    assert L ** 3 / (3 * E * I) < 0.05 * (1 / K_L + L ** 2 / K_B)


def robot_attachment(**change):
    """The preset's attachment in image space, at the sample case's robot base pose."""
    cfg = preset_source("robot")
    rc = RobotConfig(**cfg)
    return AttachmentConfig(**{**cfg["attachment"], **change}).build(rc.base_rotation(), np.asarray(rc.base_translation_mm))


def independent_mount_compliance(att, factors):
    """The frame's mount compliance assembled here from scratch: frame beams as the preset gives
    them, each screw a titanium beam to its interface node, each interface a 12-DOF zero-length
    spring element to a fixed bone node in axes built here (another cross direction than the
    model's), the full stiffness solved without condensation."""
    cfg = preset_source("robot")
    rc = RobotConfig(**cfg)
    ac = AttachmentConfig(**cfg["attachment"])
    R, t = rc.base_rotation(), np.asarray(rc.base_translation_mm)
    nodes = np.asarray(ac.nodes_mm) @ R.T + t
    sp = ac.screw
    dirs = [np.asarray(s.direction) @ R.T for s in ac.screws]
    dirs = [v / np.linalg.norm(v) for v in dirs]
    n0, ns = len(nodes), len(dirs)
    tips = np.array([nodes[s.node] + sp.free_length_mm * v for s, v in zip(ac.screws, dirs, strict=True)])
    allnodes = np.vstack([nodes, tips, tips])                  # bone nodes coincide with the tips
    fr = SpaceFrame(allnodes, fixed=list(range(n0 + ns, n0 + 2 * ns)))
    K = np.zeros((fr.n_dof, fr.n_dof))
    for b, beam in zip(ac.beams, att_beams_refs(ac, R), strict=True):
        i, j = b.nodes
        L = np.linalg.norm(nodes[j] - nodes[i])
        sec = ac.sections[b.section].build()
        K += fr.scatter(i, j, fr.element_matrix(i, j, local_stiffness(L, sec), beam))
    f = att.expand(np.asarray(factors, float))
    for k, (s, v) in enumerate(zip(ac.screws, dirs, strict=True)):
        j = n0 + k
        sec = Section.round(sp.E_mpa, sp.E_mpa / 2.6, sp.diameter_mm)
        K += fr.scatter(s.node, j, fr.element_matrix(s.node, j, local_stiffness(sp.free_length_mm, sec)))
        a = np.cross(v, [0.3, 0.9, -0.2])
        a /= np.linalg.norm(a)
        lam = np.stack([v, a, np.cross(v, a)])
        kt = lam.T @ np.diag([f[k, 0] * sp.axial_stiffness_n_per_mm, f[k, 1] * sp.lateral_stiffness_n_per_mm,
                              f[k, 1] * sp.lateral_stiffness_n_per_mm]) @ lam
        kr = lam.T @ np.diag([f[k, 2] * sp.torsional_stiffness_nmm_per_rad, f[k, 1] * sp.bending_stiffness_nmm_per_rad,
                              f[k, 1] * sp.bending_stiffness_nmm_per_rad]) @ lam
        kk = np.zeros((6, 6))
        kk[:3, :3], kk[3:, 3:] = kt, kr
        K += fr.scatter(j, n0 + ns + k, np.block([[kk, -kk], [-kk, kk]]))
    E = np.zeros((fr.n_dof, 6))
    E[6 * ac.mount_node + np.arange(6), np.arange(6)] = 1.0
    return fr.solve(K, E)[6 * ac.mount_node + np.arange(6)]


def att_beams_refs(ac, R):
    return [None if b.y_ref is None else np.asarray(b.y_ref) @ R.T for b in ac.beams]


def test_mount_compliance_against_an_independent_frame_solution():
    """Every trial's condensed, batched S(s) equals the uncondensed FE assembled independently."""
    att = robot_attachment()
    s = att.draw_factors(np.random.default_rng(11), 6)
    S = att.mount_compliances(s)
    for k in range(len(s)):
        ref = independent_mount_compliance(att, s[k])
        assert np.abs(S[k] - ref).max() < 1e-9 * np.abs(ref).max()
    # and the factors act: the weakest and the strongest screws differ by far more than that
    lo, hi = att.mount_compliance(np.full(att.n_factors, 0.75)), att.mount_compliance(np.ones(att.n_factors))
    assert np.abs(lo - hi).max() > 0.05 * np.abs(hi).max()


def test_kept_compliances_are_the_solve_for_equal_factors_only():
    """A stream's second request for the same factors returns the same numbers as a fresh solve;
    other factors (even of the same shape) are solved anew, and callers may not alter the kept ones."""
    att = robot_attachment()
    f1 = att.draw_factors(np.random.default_rng(1), 40)
    f2 = att.draw_factors(np.random.default_rng(2), 40)
    first = att.mount_compliances(f1)
    first[:] = 0.0                                            # a caller writing into its answer
    again = att.mount_compliances(f1.copy())
    assert np.array_equal(again, att._solve_compliances(f1))
    other = att.mount_compliances(f2)
    assert np.array_equal(other, att._solve_compliances(f2)) and not np.array_equal(other, again)
    env = att.envelope()
    env[:] = 0.0
    assert np.array_equal(att.envelope(), att.mount_compliance(np.full(att.n_factors, att.factor_range[0])))


def test_psd_check_decides_as_the_eigenvalues_do():
    """errormodel._psd: positive definite, singular semidefinite and within-tolerance parts pass;
    a part with an eigenvalue below -tol fails (as numpy's eigenvalues say)."""
    from margins.engine.errormodel import _psd
    rng = np.random.default_rng(4)
    X = rng.standard_normal((300, 3, 3))
    pd = X @ np.swapaxes(X, 1, 2)
    u = rng.standard_normal((300, 3, 1))
    rank1 = u @ np.swapaxes(u, 1, 2)
    tol = 1e-9
    assert _psd(pd, tol) and _psd(rank1, tol)
    assert _psd(rank1 - 0.5 * tol * np.eye(3), tol)           # within the tolerance
    bad = rank1.copy()
    bad[7] -= 10 * tol * np.eye(3)
    assert np.linalg.eigvalsh(bad).min() < -tol and not _psd(bad, tol)


def test_tip_compliance_matches_rigid_arm_fe():
    """A^T S A f equals the tip displacement of an FE model with a very stiff arm mount -> tip."""
    att = robot_attachment()
    s = np.linspace(0.76, 0.99, att.n_factors)
    p = np.array([[8.0, -12.0, 5.0]])
    C = att.tip_compliance(p, s)[0]
    assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    nodes = np.vstack([att.frame.nodes, p])
    fr = SpaceFrame(nodes, att.frame.fixed)
    K = np.zeros((fr.n_dof, fr.n_dof))
    n0 = att.frame.n_dof
    K[:n0, :n0] = att.stiffness(s)
    rigid = Section(1e9, 1e9, 1e4, 1e6, 1e6, 1e6)  # ~1e-7 of the frame's compliance
    m, tip = att.mount_node, len(nodes) - 1
    L = np.linalg.norm(p[0] - att.mount)
    K += fr.scatter(m, tip, fr.element_matrix(m, tip, local_stiffness(L, rigid)))
    for f in np.eye(3):
        load = np.zeros(fr.n_dof)
        load[6 * tip:6 * tip + 3] = f
        u = fr.solve(K, load)[6 * tip:6 * tip + 3, 0]
        assert np.abs(u - C @ f).max() < 1e-6 * np.abs(C).max()


def test_weaker_screws_more_compliant_and_the_envelope_bounds_every_draw():
    att = robot_attachment()
    p = np.array([[0.0, 0.0, 0.0], [15.0, -10.0, 5.0]])
    c_lo = att.tip_compliance(p, np.full(att.n_factors, 0.75))
    c_hi = att.tip_compliance(p, np.full(att.n_factors, 1.0))
    assert np.all(np.linalg.eigvalsh(c_lo - c_hi) > 0)
    env = att.envelope()
    S = att.mount_compliances(att.draw_factors(np.random.default_rng(3), 500))
    assert np.linalg.eigvalsh(env - S).min() > -1e-12 * np.abs(env).max()
    # each kind acts on its own: axial and lateral by per cent (a tripod carries the mount's loads
    # as axial and shear forces at the feet), torsion barely (it would need a twisting foot)
    stiff = np.trace(att.mount_compliance(np.ones(att.n_factors))[:3, :3])
    for kind, gain in ((0, 1.01), (1, 1.05), (2, 1.0)):
        f = np.ones((len(att.screws), 3))
        f[:, kind] = 0.75
        assert np.trace(att.mount_compliance(f.ravel())[:3, :3]) > gain * stiff


def test_screw_stiffness_draws_within_range():
    src = Robot(RobotConfig(**preset_source("robot")), SourceContext(grid=None))
    theta = src.draw_shared(np.random.default_rng(5), 4000)
    s = src.stiffness_factors(theta)
    assert s.shape == (4000, 9)  # 3 screws x (axial, lateral, torsion)
    assert s.min() >= 0.75 and s.max() <= 1.0
    assert s.min() < 0.76 and s.max() > 0.99  # the whole range is used
    assert abs(s.mean() - 0.875) < 0.005
    assert np.abs(np.corrcoef(s.T) - np.eye(9)).max() < 0.06     # per screw and kind independent


def test_weight_component_into_skull_dropped():
    base = dict(nodes=[[0.0, 0.0, 0.0]], beams=[], mount_node=0,
                screws=[Screw(0, np.array([1.0, 0.0, 0.0]), 5.0, 2.0, 110000.0, K_A, K_L, K_B, K_T)])
    n = np.array([1.0, 0.0, 0.0])
    att = Attachment(**base, robot_mass_kg=2.0, gravity_direction=(0.6, 0.8, 0.0), skull_inward_normal=n)
    f = att.weight_force()
    assert abs(f @ n) < 1e-12
    assert np.allclose(f, [0.0, 2.0 * 9.80665 * 0.8, 0.0])
    # pulling away from the skull is kept
    att = Attachment(**base, robot_mass_kg=2.0, gravity_direction=(-0.6, 0.8, 0.0), skull_inward_normal=n)
    assert np.allclose(att.weight_force(), 2.0 * 9.80665 * np.array([-0.6, 0.8, 0.0]))


# --- the engine uses each trial's compliance at every point ------------------------------------------
def attachment_only(**att_change):
    """The preset's robot with rigid joints and no kinematic error or weight: what moves the tip
    is the milling force through the positioning frame and the screws alone."""
    cfg = preset_source("robot")
    for j in cfg["joints"]:
        for k in ("backlash", "homing_std", "encoder_resolution", "origin_calibration_std_mm",
                  "axis_calibration_std_rad"):
            j[k] = 0.0
        j["stiffness"], j["virtual_stiffness"] = None, None
    cfg["tip_calibration_std_mm"], cfg["async_control_mm"] = 0.0, 0.0
    cfg["attachment"] = {**cfg["attachment"], "robot_mass_kg": 0.0, **att_change}
    return Robot(RobotConfig(**cfg), SourceContext(grid=None))


PTS = np.array([[x, y, z] for x in (-12.0, -8.0, -4.0) for y in (-10.0, 10.0) for z in (-10.0, 10.0)])


def engine_draws(src, n_trials, seed=3):
    """The engine's displacements of `src` at PTS, and its per-point unit vectors and factors."""
    from margins.engine.errormodel import ErrorModel
    from margins.engine.kernel import point_draws
    model = ErrorModel([src], seed=seed)
    stream = model.stream("rank", n_trials)
    vids = np.arange(len(PTS), dtype=np.uint64) * np.uint64(7919)
    e = model.displacements(PTS, stream, vids)
    c = model.mount_col
    u = point_draws(vids, np.arange(n_trials), model.fam, model.colkey, stream.key)[:, :, c:c + 3]
    return e, u, src.stiffness_factors(stream.theta)


@pytest.mark.slow
def test_each_trial_moves_every_point_by_its_own_screws():
    """The engine's displacement is F A^T S(s_k) A u for the trial's own factors s_k (S from the
    independent frame solution) at every point; in the trials whose every screw is weaker than the
    mean draw, every point deflects more along its force than the mean compliance gives, and in
    those whose every screw is stiffer, every point deflects less (not an average over points)."""
    src = attachment_only()
    att = src.attachment
    T = 20_000
    e, u, s = engine_draws(src, T)
    F = src.force
    A = att.transfer(PTS)
    for k in range(0, T, 2500):
        S = independent_mount_compliance(att, s[k])
        ref = F * np.einsum("pki,kl,plj,pj->pi", A, S, A, u[k])
        assert np.abs(e[k] - ref).max() < 1e-9 * np.abs(ref).max()
    C_mean = att.tip_compliance(PTS, np.full(att.n_factors, 0.875))
    along = np.einsum("tpi,tpi->tp", e, u) / (F * np.einsum("tpi,pij,tpj->tp", u, C_mean, u))
    weak, strong = np.all(s < 0.875, axis=1), np.all(s > 0.875, axis=1)
    assert weak.sum() >= 15 and strong.sum() >= 15                 # 20 000 / 512 expected each
    assert np.all(along[weak] > 1.0) and np.all(along[strong] < 1.0)
    assert along[weak].min() > 1.005                               # by a clear margin, not rounding


@pytest.mark.slow
def test_screw_randomisation_changes_the_tip_error_distribution():
    """Drawn interfaces (75-100 % of nominal) against nominal ones, on the same force directions:
    the mean tip deflection grows measurably, by what an independent frame solution over the same
    draws gives."""
    T = 6000
    drawn, u, s = engine_draws(attachment_only(), T)
    nominal, u1, _ = engine_draws(attachment_only(stiffness_range=[1.0, 1.0]), T)
    assert np.array_equal(u, u1)                                   # common random numbers
    a, b = np.linalg.norm(drawn, axis=2).mean(axis=1), np.linalg.norm(nominal, axis=2).mean(axis=1)
    diff = a - b
    assert diff.mean() > 10 * diff.std() / np.sqrt(T)              # decisive
    assert 1.04 < a.mean() / b.mean() < 1.25                       # 1/0.875 on the interface share
    # independent: the frame solved from scratch on 150 of the trials
    src = attachment_only()
    att, F, A = src.attachment, src.force, src.attachment.transfer(PTS)
    pick = np.arange(0, T, T // 150)
    ind = np.array([np.linalg.norm(F * np.einsum("pki,kl,plj,pj->pi", A, independent_mount_compliance(att, s[k]),
                                                  A, u[k]), axis=1).mean() for k in pick])
    assert np.allclose(ind, a[pick], rtol=1e-9)
    S1 = independent_mount_compliance(att, np.ones(att.n_factors))
    ind1 = np.array([np.linalg.norm(F * np.einsum("pki,kl,plj,pj->pi", A, S1, A, u[k]), axis=1).mean()
                     for k in pick])
    assert np.allclose(ind1, b[pick], rtol=1e-9)


@pytest.mark.slow
def test_engine_counts_with_the_mount_term_match_a_brute_force_hit_test():
    """TrialModel's failing trials (culled, numba) equal an independent hit test of the tips the
    documented form gives (ErrorModel.displacements at each voxel's own position) on a crop whose
    origin is far from the image's: the mount's arms are taken at the voxels themselves."""
    from margins.core.geometry import Grid
    from margins.engine.errormodel import ErrorModel
    from margins.engine.region import make_crop
    from margins.engine.trial import TrialModel
    from tests import synth
    src = attachment_only()
    src.force *= 8.0                                   # a large force: the mount term decides
    grid = Grid((60, 50, 44), (0.3, 0.3, 0.3), (-13.0, -7.0, -6.5), synth.IDENTITY)
    pts = grid.index_to_physical(np.argwhere(np.ones(grid.size, bool)).astype(float)).reshape(grid.size + (3,))
    mask = np.linalg.norm(pts - [-4.0, 1.0, 0.0], axis=-1) <= 1.0
    crop = make_crop(mask, grid, 2.0)
    assert np.asarray(crop.lo).min() > 5 and not crop.extrude.any()   # well inside the image
    model = ErrorModel([src], seed=2)
    S = mask[crop.slices]
    tm = TrialModel(model, crop, S, grid)
    stream = model.stream("rank", 300)
    rows = np.argwhere((tm.sd > 0) & (tm.sd < 1.2))
    counts = tm.counts(rows, stream)
    phys = crop.grid.index_to_physical(rows.astype(float))
    e = model.displacements(phys, stream, tm.voxel_ids(rows))
    q = rows[None].astype(float) + np.einsum("ij,tpj->tpi", tm.minv, e)
    hits = synth.in_cells(S, q.reshape(-1, 3)).reshape(len(stream.theta), len(rows))
    assert counts.sum() > 50
    assert np.abs(counts - hits.sum(axis=0)).sum() <= 2   # the einsum's and the kernel's rounding


def test_mount_term_is_right_for_an_improper_ct_direction():
    """A CT stored with one axis flipped (det D = -1): the moment r x u is a pseudo-vector; the
    engine's mount part equals F A^T S A D u written out in image space."""
    from errormodels.robot_config import base_rotation
    from margins.core.geometry import Grid
    from margins.engine.errormodel import ErrorModel, mount_displacements
    from margins.engine.kernel import point_draws
    D = base_rotation(rotation_deg=[10.0, -20.0, 15.0]) @ np.diag([1.0, 1.0, -1.0])
    grid = Grid((40, 40, 40), (0.3, 0.3, 0.3), (-10.0, -6.0, 6.0), tuple(D.ravel()))
    cfg = preset_source("robot")
    cfg["attachment"] = {**cfg["attachment"], "robot_mass_kg": 0.0}
    src = Robot(RobotConfig(**cfg), SourceContext(grid=grid))
    assert np.linalg.det(src.ct_axes) < 0
    model = ErrorModel([src], seed=4)
    stream = model.stream("rank", 50)
    vids = np.arange(len(PTS), dtype=np.uint64)
    c = model.mount_col
    u = point_draws(vids, np.arange(50), model.fam, model.colkey, stream.key)[:, :, c:c + 3]
    got = mount_displacements(model.mount_arms(PTS), stream.mount, u) @ model.mount_axes.T
    att, F = src.attachment, src.force
    A = att.transfer(PTS)
    S = att.mount_compliances(src.stiffness_factors(stream.theta))
    want = F * np.einsum("pki,tkl,plj,tpj->tpi", A, S, A, u @ D.T)
    assert np.abs(got - want).max() < 1e-12 * np.abs(want).max()
