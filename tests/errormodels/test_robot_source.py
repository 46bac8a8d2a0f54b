"""The `robot` source: config, base-form layout, couplings, linear vs exact, density force."""

import copy

import numpy as np
import pytest
from pydantic import ValidationError

from errormodels import source_types
from errormodels.base import SourceContext
from errormodels.robot import Robot, RobotConfig
from margins.core.geometry import Grid
from margins.engine.errormodel import mount_displacements
from tests.synth import preset_source, sample_placement

RAW = preset_source("robot")
CTX = SourceContext(grid=None)


def make(cfg, ctx=CTX):
    return Robot(RobotConfig(**cfg), ctx)


def xi_draws(terms, T, P, rng):
    """What the engine does: fresh standard draws per (trial, point) for every term."""
    out = []
    for t in terms:
        d = t.L.shape[2]
        if t.family == "normal":
            x = rng.standard_normal((T, P, d))
        elif t.family == "uniform":
            x = rng.uniform(-1, 1, (T, P, d))
        elif t.family == "sign":
            x = rng.choice([-1.0, 1.0], (T, P, d))
        else:
            x = rng.standard_normal((T, P, 3))
            x /= np.linalg.norm(x, axis=2, keepdims=True)
        out.append(x)
    return out


def linear(src, pts, theta, xi):
    """The engine's form: G theta + L xi, plus a mount term's trial compliance on its unit vector."""
    e = np.einsum("pim,tm->tpi", src.shared_sensitivity(pts), theta)
    for t, x in zip(src.point_terms(pts), xi, strict=True):
        e = e + np.einsum("pid,tpd->tpi", t.L, x)
        if t.family == "mount":
            e = e + mount_displacements(src.mount_arms(pts), src.mount_compliances(theta).reshape(len(theta), 36), x)
    return e


def cube(n, seed=0):
    return np.random.default_rng(seed).uniform(-20, 20, (n, 3))


def xyz_stage(**joint_kw):
    """Three prismatic stages (base = image frame), nothing else."""
    j = [dict(type="prismatic", axis=a, **joint_kw) for a in ([1, 0, 0], [0, 1, 0], [0, 0, 1])]
    return {"type": "robot", "joints": j, "tool_tip_mm": [0, 0, -50.0]}


# --- registration and config ------------------------------------------------------------------

def test_registered_and_strict():
    assert source_types()["robot"] is Robot
    bad = copy.deepcopy(RAW)
    bad["tip_forse_n"] = 3.0
    with pytest.raises(ValidationError):
        RobotConfig(**bad)
    bad = copy.deepcopy(RAW)
    bad["joints"][0]["virtual_stiffness"] = [1e7, 1e7]  # prismatic needs 3
    with pytest.raises(ValidationError, match="virtual_stiffness"):
        RobotConfig(**bad)
    bad = copy.deepcopy(RAW)
    bad["attachment"]["beams"][0]["section"] = "nope"
    with pytest.raises(ValidationError, match="unknown section"):
        RobotConfig(**bad)


def test_layout_of_the_mastoid_block():
    src = make(RAW)
    # homing 4 + lengths 4x3 + tip 3 + axes 4x3 + interface factors 3 screws x 3 kinds + the
    # mount's motion under the weight 6
    assert src.shared_dim == 4 + 12 + 3 + 12 + 9 + 6
    pts = cube(7)
    G = src.shared_sensitivity(pts)
    assert G.shape == (7, 3, src.shared_dim)
    fam = [(t.family, t.L.shape[2]) for t in src.point_terms(pts)]
    assert fam == [("sign", 3), ("uniform", 4), ("uniform", 3), ("mount", 3)]
    assert src.coupling == "mixed" and src.has_mount
    th = src.draw_shared(np.random.default_rng(0), 5)
    s = th[:, 31:40]
    assert np.all((s >= 0.75) & (s <= 1.0)) and np.all(G[:, :, 31:40] == 0.0)   # factors act via S_k
    # the weight columns hold S(s) w exactly, with G = A(r)^T
    att = src.attachment
    assert np.allclose(th[:, 40:], att.weight_motions(s), rtol=1e-12, atol=0)
    assert np.allclose(G[:, :, 40:], np.swapaxes(att.transfer(pts), 1, 2))


def test_exact_is_zero_without_errors():
    cfg = copy.deepcopy(RAW)
    cfg["attachment"]["robot_mass_kg"] = 0.0
    src = make(cfg)
    pts = cube(20)
    theta = np.zeros((1, src.shared_dim))
    theta[:, src._slices["att"]] = 1.0               # nominal screws; no weight, no errors
    xi = [np.zeros((1, 20, t.L.shape[2])) for t in src.point_terms(pts)]
    assert np.abs(src.exact_displacement(pts, theta, xi)).max() < 1e-9


def test_weight_alone_linear_and_exact_agree():
    """Only the robot's weight (theta: screw factors + the mount's motion): a 10-20 um static sag, the same
    in the linear and the exact model, and its into-skull component is dropped."""
    src = make(RAW)
    pts = cube(20)
    theta = src.draw_shared(np.random.default_rng(3), 50)
    theta[:, :4 + 12 + 3 + 12] = 0.0  # no kinematic errors
    xi = [np.zeros((50, 20, t.L.shape[2])) for t in src.point_terms(pts)]
    exact = src.exact_displacement(pts, theta, xi)
    lin = linear(src, pts, theta, xi)
    size = np.linalg.norm(exact, axis=2)
    assert size.mean() > 1e-3 and size.max() < 0.04
    assert np.abs(exact - lin).max() < 0.02 * size.max()
    f = src.attachment.weight_force()
    assert abs(f @ src.attachment.skull_inward_normal) < 1e-12 and np.linalg.norm(f) > 1.0


def test_unreachable_target_names_point():
    src = make(RAW)
    with pytest.raises(ValueError, match=r"robot: point \(0\.000, 0\.000, 40\.000\) mm is unreachable"):
        src.shared_sensitivity(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 40.0]]))


# --- couplings ---------------------------------------------------------------------------------

def test_shared_homing_identical_for_all_points_per_point_backlash_differs():
    cfg = xyz_stage(homing_std=0.01, backlash=0.005)
    src = make(cfg)
    pts = cube(50)
    G = src.shared_sensitivity(pts)
    assert src.shared_dim == 3
    assert np.abs(G - G[0]).max() < 1e-12  # point-independent: one displacement per trial
    rng = np.random.default_rng(1)
    theta = src.draw_shared(rng, 2000)
    e_shared = np.einsum("pim,tm->tpi", G, theta)
    assert np.abs(e_shared - e_shared[:, :1]).max() < 1e-12
    assert np.allclose(e_shared[:, 0].std(axis=0), 0.01, rtol=0.05)
    (term,) = src.point_terms(pts)
    assert term.family == "sign"
    assert np.allclose(term.L, 0.005 * np.eye(3))
    xi = xi_draws([term], 200, 50, rng)
    e = src.exact_displacement(pts, np.zeros((200, 3)), xi)
    assert np.allclose(np.abs(e), 0.005, atol=1e-12)  # exactly +-b per axis
    # fresh per point: points of one trial disagree
    assert np.mean(np.all(e[:, 0] == e[:, 1], axis=1)) < 0.3


def test_mastoid_shared_columns_structure():
    """Prismatic homing and the tip calibration move all points alike (the tilt is held fixed);
    the tilt's homing column is u x r = x_base x (-95 z_base) = 95 y_base mm/rad, by hand."""
    src = make(RAW)
    pts = cube(30)
    G = src.shared_sensitivity(pts)
    home = G[:, :, :4]
    assert np.abs(home[:, :, :3] - home[0, :, :3]).max() < 1e-12
    R, _, _ = sample_placement()
    assert np.allclose(home[:, :, 3], R @ [0.0, 95.0, 0.0], atol=1e-9)   # x_base x (-95 z_base) = 95 y_base
    tip = G[:, :, 4 + 12:4 + 15]
    assert np.abs(tip - tip[0]).max() < 1e-8
    # axis calibration columns of the prismatic stages grow with the stroke: point dependent
    axes = G[:, :, 4 + 15:4 + 24]
    assert np.abs(axes - axes[0]).max() > 1e-3


# --- linear vs exact -----------------------------------------------------------------------------

def test_linear_matches_exact_full_block():
    src = make(RAW)
    pts = cube(40, seed=3)
    rng = np.random.default_rng(11)
    T = 150
    theta = src.draw_shared(rng, T)
    xi = xi_draws(src.point_terms(pts), T, len(pts), rng)
    exact = src.exact_displacement(pts, theta, xi)
    lin = linear(src, pts, theta, xi)
    rel = np.sqrt(((exact - lin) ** 2).sum(-1).mean()) / np.sqrt((exact ** 2).sum(-1).mean())
    assert rel < 0.02


def test_linear_matches_exact_with_tilted_spindle_and_large_errors():
    """A tilted spindle (aim rule) and 10x calibration errors: still first-order accurate."""
    cfg = copy.deepcopy(RAW)
    cfg["redundancy"] = {"rule": "aim_from_point", "point_mm": [-120.0, 0.0, 0.0]}
    for j in cfg["joints"]:
        j["axis_calibration_std_rad"] = 1e-3
        j["homing_std"] *= 5
    src = make(cfg)
    pts = cube(25, seed=4)
    rng = np.random.default_rng(12)
    theta = src.draw_shared(rng, 100)
    xi = xi_draws(src.point_terms(pts), 100, len(pts), rng)
    exact = src.exact_displacement(pts, theta, xi)
    lin = linear(src, pts, theta, xi)
    rel = np.sqrt(((exact - lin) ** 2).sum(-1).mean()) / np.sqrt((exact ** 2).sum(-1).mean())
    assert rel < 0.02
    # the exact model really is nonlinear here (the test would notice a linear 'exact')
    big = theta.copy()
    big[:, :31] *= 30                                # the kinematic errors
    ex_big = src.exact_displacement(pts, big, xi)
    lin_big = linear(src, pts, big, xi)
    assert np.abs(ex_big - lin_big).max() > 1e-3


# --- force ---------------------------------------------------------------------------------------

def test_force_term_is_F_times_compliance():
    cfg = copy.deepcopy(RAW)
    del cfg["attachment"]
    src = make(cfg)
    pts = cube(10)
    (force,) = [t for t in src.point_terms(pts) if t.family == "sphere"]
    q = src.joint_values(pts)
    C = src.chain.compliance(q, src.stiffness)
    assert np.allclose(force.L, RAW["tip_force_n"] * RAW["safety_factor"] * C)  # F x safety factor
    # with the attachment the same unit vector goes through the trial's frame compliance too
    full = make(RAW)
    (force2,) = [t for t in full.point_terms(pts) if t.family == "mount"]
    assert np.allclose(force2.L, force.L)
    arms = full.mount_arms(pts)
    assert np.allclose(arms[:, :3], pts - full.attachment.mount)
    assert np.allclose(arms[:, 3], RAW["tip_force_n"] * RAW["safety_factor"])
    assert np.linalg.eigvalsh(full.envelope()).min() > 0


def test_force_from_density_mapping():
    grid = Grid((20, 20, 20), (1.0, 1.0, 1.0), (-10.0, -10.0, -10.0), (1, 0, 0, 0, 1, 0, 0, 0, 1))
    img = np.zeros((20, 20, 20))
    img[:, :, :] = np.arange(20)[:, None, None] * 100.0  # HU = 100 * i
    cfg = xyz_stage(stiffness=1000.0)
    cfg.update(tip_force_n=10.0, safety_factor=2.0,
               force_from_density={"hu": [500.0, 1500.0], "factor": [0.25, 1.0], "radius_vox": 0})
    src = make(cfg, SourceContext(grid=grid, image=img))
    # i = 0 (HU 0, clamped low), i = 10 (HU 1000: half way), i = 19 (HU 1900, clamped high)
    pts = np.array([[-10.0, 0.0, 0.0], [0.0, 0.0, 0.0], [9.0, 0.0, 0.0], [-3.0, 0.0, 0.0]])
    F = src.force_magnitude(pts)
    assert np.allclose(F, 20.0 * np.array([0.25, 0.625, 1.0, 0.25 + 0.75 * 0.2]))
    (t,) = src.point_terms(pts)
    assert np.allclose(t.L[:, 0, 0], F / 1000.0)  # prismatic x: compliance 1/k along x
    # neighbourhood mean: radius 1 around i = 10 is still 1000 HU (symmetric)
    cfg["force_from_density"]["radius_vox"] = 1
    src = make(cfg, SourceContext(grid=grid, image=img))
    assert np.isclose(src.force_magnitude(pts[1:2])[0], 20.0 * 0.625)
    with pytest.raises(ValueError, match="needs the CT image"):
        make(cfg)


# --- calibration guard ----------------------------------------------------------------------------

def test_mean_free_space_error_in_planned_range():
    """The robot block alone gives ~0.3-0.4 mm mean |e| (tip force and the screw-bone interface
    included); with registration and distortion the preset lands in 0.3-0.5 mm at the mastoid
    (tests/test_presets.py)."""
    src = make(RAW)
    pts = np.array([[0.0, 0.0, 0.0], [20.0, 20.0, 20.0], [-20.0, -20.0, -20.0]])
    rng = np.random.default_rng(5)
    T = 4000
    theta = src.draw_shared(rng, T)
    e = linear(src, pts, theta, xi_draws(src.point_terms(pts), T, 3, rng))
    mean = np.linalg.norm(e, axis=2).mean(axis=0)
    assert np.all((mean > 0.25) & (mean < 0.45))
