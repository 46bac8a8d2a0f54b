"""Serial-chain kinematics: FK/IK, perturbed FK by hand, Jacobians, compliance with virtual joints."""

import numpy as np
import pytest

from errormodels.kinematics import PRISMATIC, REVOLUTE, Chain, Joint, RedundancyRule
from errormodels.rotations import axis_angle_matrix, rotvec_to_matrix

RNG = np.random.default_rng(20240601)


def mastoid_chain(stroke=60.0, **kw):
    """3 prismatic stages + a tilt joint, base placed so the 40 mm cube around the image origin is
    reachable (as the robot of configs/bone_attached_mastoidectomy.yaml; longer strokes so tilted spindles reach too)."""
    base = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]]).T
    lim = (-stroke, stroke)
    joints = (
        Joint(PRISMATIC, [1, 0, 0], [0, 0, 0], lim, "x"),
        Joint(PRISMATIC, [0, 1, 0], [0, 0, 20], lim, "y"),
        Joint(PRISMATIC, [0, 0, 1], [0, 0, 20], lim, "z"),
        Joint(REVOLUTE, [1, 0, 0], [0, 0, -20], (-np.pi / 3, np.pi / 3), "tilt"),
    )
    return Chain(joints, np.array([0.0, 0.0, -95.0]), np.array([0.0, 0.0, -1.0]), base,
                 np.array([-75.0, 0.0, 0.0]), **kw)


def cube_points(n, half=20.0):
    return RNG.uniform(-half, half, (n, 3))


STIFF = np.array([2e4, 1.5e7, 1.5e7, 1.5e7] * 3 + [1.5e6, 2e7])


# --- FK / IK ----------------------------------------------------------------------------------

@pytest.mark.parametrize("rule", [
    RedundancyRule("fixed", (0.0,)),
    RedundancyRule("fixed", (np.deg2rad(12.0),)),
    RedundancyRule("spindle_direction", direction=np.array([1.0, 0.2, -0.3])),
    RedundancyRule("aim_from_point", point=np.array([-60.0, 5.0, -10.0])),
])
def test_fk_of_ik_is_identity(rule):
    chain = mastoid_chain()
    pts = cube_points(500)
    q = chain.inverse(pts, rule)
    res = np.abs(chain.forward(q) - pts).max()
    assert res < 1e-9


def test_ik_rule_orients_spindle():
    chain = mastoid_chain()
    a = np.array([-60.0, 5.0, -10.0])
    pts = cube_points(50)
    q = chain.inverse(pts, RedundancyRule("aim_from_point", point=a))
    fr = chain._frames(q, None)
    s = fr["R_final"] @ chain.spindle
    d = (pts - a) / np.linalg.norm(pts - a, axis=1, keepdims=True)
    # the spindle (rotating about image +y) is the best reachable approximation of d:
    # no other tilt angle gives a larger s . d
    best = np.einsum("pi,pi->p", s, d)
    for dq in (-1e-3, 1e-3):
        q2 = q.copy()
        q2[:, 3] += dq
        s2 = chain._frames(q2, None)["R_final"] @ chain.spindle
        assert np.all(np.einsum("pi,pi->p", s2, d) <= best + 1e-12)
    # and in the plane perpendicular to the tilt axis (image y) it is exactly aligned
    u = np.array([0.0, 1.0, 0.0])
    dp = d - np.outer(d @ u, u)
    dp /= np.linalg.norm(dp, axis=1, keepdims=True)
    assert np.allclose(s, dp, atol=1e-12)


def test_unreachable_point_names_point():
    chain = mastoid_chain(stroke=30.0)
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 45.0, 0.0]])
    with pytest.raises(ValueError, match=r"\(0\.000, 45\.000, 0\.000\) mm is unreachable: joint x needs 45 mm"):
        chain.inverse(pts, RedundancyRule("fixed", (0.0,)))


# --- perturbed FK by hand -----------------------------------------------------------------------

def test_prismatic_axis_tilt_by_hand():
    a = 2e-3  # rad, tilt of the x axis about z
    o = np.array([1.0, 2.0, 3.0])
    c = np.array([0.0, 0.0, -50.0])
    chain = Chain((Joint(PRISMATIC, [1, 0, 0], o),), c, axis_rotations=np.array([[0.0, 0.0, a]]))
    q = np.array([[7.0], [-12.0]])
    want = o + q * np.array([np.cos(a), np.sin(a), 0.0]) + c
    assert np.abs(chain.forward(q) - want).max() < 1e-12
    # a length error is added to the origin
    chain2 = chain.perturbed(d_origins=[[0.01, -0.02, 0.03]], d_tip=[0.0, 0.0, 0.05])
    assert np.abs(chain2.forward(q) - (want + [0.01, -0.02, 0.08])).max() < 1e-12


def test_revolute_axis_tilt_by_hand():
    b = 3e-3  # tilt of the z axis about x: u* = (0, -sin b, cos b)
    L = 80.0
    chain = Chain((Joint(REVOLUTE, [0, 0, 1], [0, 0, 0]),), np.array([L, 0.0, 0.0]),
                  spindle=np.array([1.0, 0.0, 0.0]), axis_rotations=np.array([[b, 0.0, 0.0]]))
    q = np.array([[0.3], [-1.1], [0.0]])
    s, c = np.sin(b), np.cos(b)
    # Rodrigues with v = (L, 0, 0) perpendicular to u*: v cos q + (u* x v) sin q
    want = np.column_stack([L * np.cos(q[:, 0]), L * c * np.sin(q[:, 0]), L * s * np.sin(q[:, 0])])
    assert np.abs(chain.forward(q) - want).max() < 1e-12


def test_base_pose_applied():
    R = rotvec_to_matrix(np.array([0.2, -0.4, 0.9]))
    t = np.array([10.0, -5.0, 3.0])
    chain = Chain((Joint(PRISMATIC, [0, 0, 1], [1, 2, 3]),), np.array([0.0, 4.0, 0.0]),
                  base_rotation=R, base_translation=t)
    q = np.array([[5.0]])
    assert np.abs(chain.forward(q)[0] - (R @ np.array([1.0, 6.0, 8.0]) + t)).max() < 1e-12


# --- Jacobians ----------------------------------------------------------------------------------

def test_joint_jacobian_matches_finite_difference():
    chain = mastoid_chain(axis_rotations=RNG.normal(0, 1e-3, (4, 3)))
    q = chain.inverse(cube_points(20), RedundancyRule("fixed", (0.2,)))
    J = chain.joint_jacobian(q)
    h = 1e-6
    for j in range(4):
        dq = np.zeros(4)
        dq[j] = h
        fd = (chain.forward(q + dq) - chain.forward(q - dq)) / (2 * h)
        assert np.abs(J[:, :, j] - fd).max() < 1e-6 * max(1.0, np.abs(fd).max())


def test_virtual_jacobian_matches_finite_difference():
    chain = mastoid_chain()
    q = chain.inverse(cube_points(10), RedundancyRule("fixed", (-0.3,)))
    J = chain.full_jacobian(q)
    assert J.shape == (10, 3, 14)
    h = 1e-7
    base = chain.forward(q)
    for k, (_j, label) in enumerate(chain.full_index()):
        if label == "q":
            continue
        v = np.zeros((len(q), 14))
        v[:, k] = h
        fp = chain.forward(q, virtual=v)
        fm = chain.forward(q, virtual=-v)
        assert np.abs((fp - fm) / (2 * h) - J[:, :, k]).max() < 1e-5
        assert np.abs(fp - base).max() > 0  # every virtual joint moves the tip


def test_geometric_jacobian_prismatic_tilt_by_hand():
    # dp/d delta_z of a prismatic x joint is q * (z x x) = q * y; lengths: identity
    chain = Chain((Joint(PRISMATIC, [1, 0, 0], [0, 0, 0]),), np.array([0.0, 0.0, -10.0]))
    q = np.array([[4.0], [-6.0]])
    Jg = chain.geometric_jacobian(q)
    assert Jg.shape == (2, 3, 9)
    assert np.abs(Jg[:, :, 0:3] - np.eye(3)).max() < 1e-9  # origin
    assert np.abs(Jg[:, :, 3:6] - np.eye(3)).max() < 1e-9  # tip
    want_z = q * np.array([0.0, 1.0, 0.0])
    want_y = q * np.array([0.0, 0.0, -1.0])  # (y x x) = -z
    assert np.abs(Jg[:, :, 8] - want_z).max() < 1e-8
    assert np.abs(Jg[:, :, 7] - want_y).max() < 1e-8
    assert np.abs(Jg[:, :, 6]).max() < 1e-8  # rotating the axis about itself does nothing


# --- compliance ---------------------------------------------------------------------------------

def test_compliance_symmetric_psd_and_14x14():
    chain = mastoid_chain()
    assert chain.n_full == 14
    q = chain.inverse(cube_points(100), RedundancyRule("fixed", (0.25,)))
    C = chain.compliance(q, STIFF)
    assert C.shape == (100, 3, 3)
    assert np.abs(C - np.transpose(C, (0, 2, 1))).max() < 1e-15
    assert np.linalg.eigvalsh(C).min() > -1e-15
    # compliance grows when a joint is softer
    soft = STIFF.copy()
    soft[12] /= 2
    assert np.all(np.trace(chain.compliance(q, soft), axis1=1, axis2=2) > np.trace(C, axis1=1, axis2=2))


def test_revolute_virtual_axis_perpendicular_to_axis_and_spindle():
    chain = mastoid_chain()
    q = chain.inverse(cube_points(5), RedundancyRule("fixed", (0.4,)))
    fr = chain._frames(q, None)
    uphi = np.einsum("pij,pj->pi", fr["R_after"][:, 3], chain._virtual_axes(q)[:, 3])
    s = fr["R_final"] @ chain.spindle
    u = fr["u_world"][:, 3]
    assert np.abs(np.einsum("pi,pi->p", uphi, u)).max() < 1e-12
    assert np.abs(np.einsum("pi,pi->p", uphi, s)).max() < 1e-12


def test_compliance_against_deflected_forward_kinematics():
    """tau = J^T f, dq = chi^-1 tau, FK(q + dq) - FK(q) = C f to first order."""
    chain = mastoid_chain()
    pts = cube_points(30)
    q = chain.inverse(pts, RedundancyRule("fixed", (0.3,)))
    C = chain.compliance(q, STIFF)
    J = chain.full_jacobian(q)
    f = RNG.normal(size=(30, 3))
    f *= 1e-3 / np.linalg.norm(f, axis=1, keepdims=True)  # small force: first order holds
    dq = np.einsum("pik,pi->pk", J, f) / STIFF
    real = chain.real_columns()
    moved = chain.forward(q + dq[:, real], virtual=dq)
    fd = moved - chain.forward(q)
    cf = np.einsum("pij,pj->pi", C, f)
    rel = np.linalg.norm(fd - cf, axis=1) / np.linalg.norm(cf, axis=1)
    assert rel.max() < 1e-5
    # scaling check (linear in the force): a 100x force gives a 100x deflection in C f
    assert np.allclose(np.einsum("pij,pj->pi", C, 100 * f), 100 * cf)


def test_rotation_helpers():
    v = np.array([0.3, -0.2, 0.5])
    R = rotvec_to_matrix(v)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R @ v, v)  # the axis is fixed
    assert np.allclose(axis_angle_matrix(np.array([0.0, 0.0, 1.0]), np.array(np.pi / 2)) @ [1, 0, 0], [0, 1, 0])


@pytest.mark.parametrize("turn", [None, 0.4])
def test_geometric_jacobian_equals_central_differences(turn):
    """Every column (link offsets, tool tip, axis rotations of the prismatic and the revolute
    joints) equals central differences of the forward kinematics, with tilted axes: the preset
    robot as configured, and a chain whose revolute joint is turned (so its tilt matters)."""
    rng = np.random.default_rng(3)
    if turn is None:
        from errormodels.base import SourceContext
        from errormodels.robot import Robot, RobotConfig
        from tests.synth import preset_source
        robot = Robot(RobotConfig(**preset_source("robot")), SourceContext(grid=None))
        chain, q = robot.chain, robot.joint_values(rng.uniform(-15, 15, (40, 3)))
    else:
        chain = mastoid_chain()
        q = chain.inverse(cube_points(40), RedundancyRule("fixed", (turn,)))
    chain = chain.perturbed(d_axes=rng.normal(0, 1e-3, (chain.n, 3)))
    n = chain.n
    exact = chain.geometric_jacobian(q)
    fd = chain.geometric_jacobian_fd(q)
    assert np.allclose(exact[:, :, :3 * n + 3], fd[:, :, :3 * n + 3], atol=1e-7)
    for i in range(n):
        cols = slice(3 * n + 3 + 3 * i, 3 * n + 6 + 3 * i)
        assert np.abs(exact[:, :, cols] - fd[:, :, cols]).max() < 1e-6
        if chain.joints[i].kind == PRISMATIC or turn:
            assert np.abs(exact[:, :, cols]).max() > 0.1    # mm/rad: a tilt moves the tip
