"""Space-frame FE of the skull attachment: beam element closed forms, screws, weight, linearisation."""


from tests.synth import preset_source
import numpy as np
import pytest

from errormodels.attachment import (Attachment, Screw, Section, SpaceFrame, element_axes,
                                    local_stiffness, to_global)
from errormodels.base import SourceContext
from errormodels.robot import Robot, RobotConfig
from errormodels.robot_config import AttachmentConfig

SEC = Section(E=69000.0, G=26000.0, A=48.0, Iy=256.0, Iz=576.0, J=600.0)


def cantilever(direction, ref, L=60.0, sec=SEC):
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    nodes = np.array([[1.0, -2.0, 3.0], [1.0, -2.0, 3.0] + L * d])
    fr = SpaceFrame(nodes, fixed=[0])
    fr.add(0, 1, fr.element_matrix(0, 1, local_stiffness(L, sec), ref))
    lam = element_axes(nodes[0], nodes[1], ref)
    return fr, lam


def tip_response(fr, force=np.zeros(3), moment=np.zeros(3)):
    load = np.zeros(12)
    load[6:9], load[9:12] = force, moment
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


def single_screw(k_a=800.0, k_t=500.0, L=5.0, d=2.0, E=110000.0, mode="per_screw"):
    screw = Screw(0, np.array([0.0, 0.0, -1.0]), L, d, E, k_a, k_t)
    return Attachment([[0.0, 0.0, 0.0]], [], 0, [screw], factor_mode=mode)


def test_single_screw_axial_torsion_lateral_and_scaling():
    k_a, k_t, L, d, E = 800.0, 500.0, 5.0, 2.0, 110000.0
    att = single_screw(k_a, k_t, L, d, E)
    I = np.pi * d ** 4 / 64
    for s_a, s_t in [(1.0, 1.0), (0.75, 0.9), (0.8, 0.75)]:
        S = att.mount_compliance([s_a, s_t])
        assert abs(S[2, 2] - 1 / (s_a * k_a)) * s_a * k_a < 1e-9  # axial spring, scaled
        assert abs(S[5, 5] - 1 / (s_t * k_t)) * s_t * k_t < 1e-9  # torsion about the screw axis
        lateral = L ** 3 / (3 * E * I)  # bending of the screw (not scaled)
        assert abs(S[0, 0] - lateral) / lateral < 1e-9


def robot_attachment(**change):
    """The preset's attachment in image space, at the sample case's robot base pose."""
    cfg = preset_source("robot")
    rc = RobotConfig(**cfg)
    return AttachmentConfig(**{**cfg["attachment"], **change}).build(rc.base_rotation(), np.asarray(rc.base_translation_mm))


def test_tip_compliance_matches_rigid_arm_fe():
    """A^T S A f equals the tip displacement of an FE model with a very stiff arm mount -> tip."""
    att = robot_attachment()
    p = np.array([[8.0, -12.0, 5.0]])
    C = att.tip_compliance(p, att.nominal_factors)[0]
    assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    # same FE plus a node at the tip joined to the mount by a (nearly) rigid beam
    nodes = np.vstack([att.frame.nodes, p])
    fr = SpaceFrame(nodes, att.frame.fixed)
    K = np.zeros((fr.n_dof, fr.n_dof))
    n0 = att.frame.n_dof
    K[:n0, :n0] = att.stiffness(att.nominal_factors)
    rigid = Section(1e9, 1e9, 1e4, 1e6, 1e6, 1e6)  # ~1e-7 of the frame's compliance
    m, tip = att.mount_node, len(nodes) - 1
    L = np.linalg.norm(p[0] - att.mount)
    K += fr.scatter(m, tip, fr.element_matrix(m, tip, local_stiffness(L, rigid)))
    for f in np.eye(3):
        load = np.zeros(fr.n_dof)
        load[6 * tip:6 * tip + 3] = f
        u = fr.solve(K, load)[6 * tip:6 * tip + 3, 0]
        assert np.abs(u - C @ f).max() < 1e-6 * np.abs(C).max()


def test_weaker_screws_more_compliant_and_linear_in_load():
    att = robot_attachment()
    p = np.array([[0.0, 0.0, 0.0], [15.0, -10.0, 5.0]])
    c_lo = att.tip_compliance(p, np.full(att.n_factors, 0.75))
    c_hi = att.tip_compliance(p, np.full(att.n_factors, 1.0))
    assert np.all(np.linalg.eigvalsh(c_lo - c_hi) > -1e-15)
    assert np.all(np.trace(c_lo, axis1=1, axis2=2) > np.trace(c_hi, axis1=1, axis2=2))
    # the mount compliance of stiffness factors s: S(s) = K(s)^-1 block; derivative by FD
    s0 = att.nominal_factors
    dS = att.mount_compliance_derivatives(s0)
    h = 1e-4
    scale = np.abs(dS).max()
    for i in range(att.n_factors):
        e = np.zeros(att.n_factors)
        e[i] = h
        fd = (att.mount_compliance(s0 + e) - att.mount_compliance(s0 - e)) / (2 * h)
        assert np.abs(fd - dS[i]).max() < 1e-6 * scale
    assert np.abs(dS[0]).max() > 0.01 * scale  # the axial factors matter


def test_screw_stiffness_draws_within_range():
    src = Robot(RobotConfig(**preset_source("robot")), SourceContext(grid=None))
    theta = src.draw_shared(np.random.default_rng(5), 4000)
    s = src.stiffness_factors(theta)
    assert s.shape == (4000, 6)  # 3 screws x (axial, torsion)
    assert s.min() >= 0.75 and s.max() <= 1.0
    assert s.min() < 0.76 and s.max() > 0.99  # the whole range is used
    assert abs(s.mean() - 0.875) < 0.005
    # per screw and kind independent
    assert np.abs(np.corrcoef(s.T) - np.eye(6)).max() < 0.06


def test_weight_component_into_skull_dropped():
    base = dict(nodes=[[0.0, 0.0, 0.0]], beams=[], mount_node=0,
                screws=[Screw(0, np.array([1.0, 0.0, 0.0]), 5.0, 2.0, 110000.0, 800.0, 500.0)])
    n = np.array([1.0, 0.0, 0.0])
    att = Attachment(**base, robot_mass_kg=2.0, gravity_direction=(0.6, 0.8, 0.0), skull_inward_normal=n)
    f = att.weight_force()
    assert abs(f @ n) < 1e-12
    assert np.allclose(f, [0.0, 2.0 * 9.80665 * 0.8, 0.0])
    # pulling away from the skull is kept
    att = Attachment(**base, robot_mass_kg=2.0, gravity_direction=(-0.6, 0.8, 0.0), skull_inward_normal=n)
    assert np.allclose(att.weight_force(), 2.0 * 9.80665 * np.array([-0.6, 0.8, 0.0]))


def test_weight_linearisation_vs_exact():
    att = robot_attachment()
    pts = np.random.default_rng(2).uniform(-20, 20, (30, 3))
    const, cols = att.weight_sensitivity(pts)
    rng = np.random.default_rng(3)
    s = att.draw_factors(rng, 200)
    exact = np.stack([att.weight_displacement(pts, si) for si in s])
    lin = const + np.einsum("pim,tm->tpi", cols, s - att.nominal_factors)
    var = exact - exact.mean(axis=0)
    err = np.sqrt(((exact - lin) ** 2).mean())
    # first order in s: the residual is the curvature of S ~ 1/s over +-14 % (about 7 % of the
    # varying part, below 1 % of the whole weight deflection); the constant is the mean over draws
    assert err < 0.10 * np.sqrt((var ** 2).mean())
    assert err < 0.015 * np.sqrt((exact ** 2).mean())
    # and it is the first-order Taylor: without the factor columns the error is much larger
    err0 = np.sqrt(((exact - const) ** 2).mean())
    assert err0 > 5 * err


def test_mean_compliance_second_order():
    """S_mean = S(s_bar) + 1/2 var S'' against Gauss-Legendre quadrature of E_s[S(s)] (one factor)."""
    att = robot_attachment(factor_mode="single")
    x, w = np.polynomial.legendre.leggauss(12)
    s = 0.875 + 0.125 * x
    mean = sum(wi / 2 * att.mount_compliance([si]) for si, wi in zip(s, w))
    err_corrected = np.abs(att.mean_mount_compliance() - mean).max()
    err_plain = np.abs(att.mount_compliance(att.nominal_factors) - mean).max()
    assert err_corrected < 0.05 * err_plain
    assert err_corrected < 1e-4 * np.abs(mean).max()


def test_force_part_bilinear_remainder_is_the_compliance_spread():
    """The dropped term A^T (S(s) - S_mean) A f: its RMS relative to the attachment's force
    deflection is the spread of the compliance over the draws (about 1 % for independent screws:
    half the compliance is the frame, and the three screws' variations partly average out)."""
    att = robot_attachment()
    pts = np.random.default_rng(4).uniform(-20, 20, (20, 3))
    rng = np.random.default_rng(6)
    s = att.draw_factors(rng, 200)
    u = rng.normal(size=(200, 20, 3))
    u /= np.linalg.norm(u, axis=2, keepdims=True)
    C0 = att.tip_compliance(pts)
    lin = np.einsum("pij,tpj->tpi", C0, u)
    exact = np.stack([np.einsum("pij,pj->pi", att.tip_compliance(pts, si), ui) for si, ui in zip(s, u)])
    rel = np.sqrt(((exact - lin) ** 2).mean()) / np.sqrt((exact ** 2).mean())
    assert 0.002 < rel < 0.03
