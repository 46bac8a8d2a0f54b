"""`navigation_chain` (H 1, 2, 22), principal axes (H 4.4) and the `segmentation` source."""


import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from errormodels import source_types
from errormodels.base import SourceContext
from errormodels.navigation import NavigationChain, NavigationConfig, principal_axes
from errormodels.rotations import rotvec_to_matrix
from errormodels.segmentation import Segmentation, SegmentationConfig
from tests import casekit

CONFIG = casekit.ROOT / "configs" / "optical_navigation.yaml"
RAW = yaml.safe_load(CONFIG.read_text())["sources"][0]
CTX = SourceContext(grid=None)
DEG = np.pi / 180


def make(cfg):
    return NavigationChain(NavigationConfig(**cfg), CTX)


def cube(n, seed=0):
    return np.random.default_rng(seed).uniform(-20, 20, (n, 3))


def draws(src, pts, T, rng, scale=1.0):
    theta = src.draw_shared(rng, T) * scale
    xi = [rng.standard_normal((T, len(pts), t.L.shape[2])) * scale for t in src.point_terms(pts)]
    return theta, xi


def linear(src, pts, theta, xi):
    e = np.einsum("pim,tm->tpi", src.shared_sensitivity(pts), theta)
    for t, x in zip(src.point_terms(pts), xi, strict=True):
        e = e + np.einsum("pid,tpd->tpi", t.L, x)
    return e


def homogeneous(R, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, t
    return m


def test_registered_and_strict():
    types = source_types()
    assert types["navigation_chain"] is NavigationChain and types["segmentation"] is Segmentation
    bad = dict(RAW, moving="nope")
    with pytest.raises(ValidationError, match="moving"):
        NavigationConfig(**bad)
    bad = dict(RAW, transforms=[dict(RAW["transforms"][0], rotation_sdt_deg=0.1)] + RAW["transforms"][1:])
    with pytest.raises(ValidationError):
        NavigationConfig(**bad)


def test_nominal_chain_places_tip_at_target():
    src = make(RAW)
    pts = cube(50)
    zero_t = np.zeros((1, src.shared_dim))
    zero_x = [np.zeros((1, 50, t.L.shape[2])) for t in src.point_terms(pts)]
    assert np.abs(src.exact_displacement(pts, zero_t, zero_x)).max() < 1e-9


def test_single_rotation_by_hand():
    w = 0.4 * DEG
    t1 = np.array([5.0, -3.0, 2.0])
    cfg = {"type": "navigation_chain", "transforms": [
        {"name": "reg", "translation_mm": t1.tolist(), "rotation_std_deg": [0.0, 0.0, 1.0]},
        {"name": "tool", "rotation_deg": [0.0, 90.0, 0.0]},
        {"name": "tip", "translation_mm": [0.0, 0.0, -150.0]}]}
    src = make(cfg)
    pts = cube(10)
    theta = np.array([[w]])
    Rz = rotvec_to_matrix(np.array([0.0, 0.0, w]))
    want = (pts - t1) @ Rz.T + t1 - pts  # rotation about the registration frame's origin
    assert np.abs(src.exact_displacement(pts, theta, [])[0] - want).max() < 1e-12
    lin = linear(src, pts, theta, [])[0]
    assert np.abs(lin - w * np.cross([0.0, 0.0, 1.0], pts - t1)).max() < 1e-12


def test_inverse_transform_matches_matrix_inverse():
    M_R = rotvec_to_matrix(np.array([0.3, 2.0, -0.4]))
    M_t = np.array([100.0, -50.0, 1500.0])
    cfg = {"type": "navigation_chain", "transforms": [
        {"name": "ref_cam", "inverse": True, "rotation_deg": (np.array([0.3, 2.0, -0.4]) / DEG).tolist(),
         "translation_mm": M_t.tolist(), "rotation_std_deg": 0.5, "translation_std_mm": 0.3},
        {"name": "tool", "rotation_deg": [160.0, 10.0, 0.0]},
        {"name": "tip", "translation_mm": [0.0, 20.0, -180.0]}]}
    src = make(cfg)
    pts = cube(5)
    rng = np.random.default_rng(2)
    theta = src.draw_shared(rng, 3)
    e = src.exact_displacement(pts, theta, [])
    R, tt, _ = src.nominal(pts)
    for k in range(3):
        w, d = theta[k, :3], theta[k, 3:]
        noisy = np.linalg.inv(homogeneous(M_R, M_t) @ homogeneous(rotvec_to_matrix(w), d))
        for p in range(5):
            rest = homogeneous(R[1], tt[p, 1]) @ homogeneous(R[2], tt[p, 2])
            tip = (noisy @ rest)[:3, 3]
            assert np.abs(tip - pts[p] - e[k, p]).max() < 1e-9


def test_sensitivity_matches_finite_difference_of_exact():
    src = make(RAW)
    pts = cube(8)
    G = src.shared_sensitivity(pts)
    h = 1e-7
    for m in range(src.shared_dim):
        th = np.zeros((2, src.shared_dim))
        th[0, m], th[1, m] = h, -h
        zero_x = [np.zeros((2, 8, t.L.shape[2])) for t in src.point_terms(pts)]
        e = src.exact_displacement(pts, th, zero_x)
        assert np.abs((e[0] - e[1]) / (2 * h) - G[:, :, m]).max() < 1e-4 * max(1.0, np.abs(G[:, :, m]).max())
    (term,) = src.point_terms(pts)
    for c in range(term.L.shape[2]):
        x = np.zeros((2, 8, term.L.shape[2]))
        x[0, :, c], x[1, :, c] = h, -h
        e = src.exact_displacement(pts, np.zeros((2, src.shared_dim)), [x])
        assert np.abs((e[0] - e[1]) / (2 * h) - term.L[:, :, c]).max() < 1e-4 * max(1.0, np.abs(term.L).max())


def test_linear_vs_exact_within_two_percent():
    src = make(RAW)
    pts = cube(30, seed=1)
    rng = np.random.default_rng(3)
    theta, xi = draws(src, pts, 2000, rng)
    exact = src.exact_displacement(pts, theta, xi)
    lin = linear(src, pts, theta, xi)
    rel = np.sqrt(((exact - lin) ** 2).sum(-1).mean()) / np.sqrt((exact ** 2).sum(-1).mean())
    assert rel < 0.02
    # at 100x the noise (degrees of rotation) the second-order terms show: the check is live
    theta, xi = draws(src, pts, 200, rng, scale=100.0)
    exact = src.exact_displacement(pts, theta, xi)
    lin = linear(src, pts, theta, xi)
    rel_big = np.sqrt(((exact - lin) ** 2).sum(-1).mean()) / np.sqrt((exact ** 2).sum(-1).mean())
    assert rel_big > 0.02


def test_couplings_shared_and_per_point():
    cfg = {"type": "navigation_chain", "transforms": [
        {"name": "reg", "translation_std_mm": [0.1, 0.2, 0.3], "coupling": "shared"},
        {"name": "tool", "rotation_deg": [10.0, 0.0, 0.0]},
        {"name": "tip", "translation_mm": [0.0, 0.0, -100.0], "translation_std_mm": 0.05,
         "coupling": "per_point"}]}
    src = make(cfg)
    pts = cube(20)
    G = src.shared_sensitivity(pts)
    assert src.shared_dim == 3 and np.abs(G - np.eye(3)).max() < 1e-12  # same shift everywhere
    rng = np.random.default_rng(4)
    theta = src.draw_shared(rng, 5000)
    assert np.allclose(theta.std(axis=0), [0.1, 0.2, 0.3], rtol=0.05)
    (term,) = src.point_terms(pts)
    assert term.family == "normal" and term.L.shape == (20, 3, 3)
    # per-point tip noise in the tool frame, mapped to image space by the tool's rotation
    R_tool = rotvec_to_matrix(np.array([10.0 * DEG, 0.0, 0.0]))
    assert np.allclose(term.L, 0.05 * R_tool)
    assert src.coupling == "mixed"


def test_principal_axes_known_sample():
    rng = np.random.default_rng(6)
    Q = rotvec_to_matrix(np.array([0.4, -0.7, 0.2]))
    sd = np.array([3.0, 1.0, 0.3])
    x = (rng.standard_normal((200000, 3)) * sd) @ Q.T + [5.0, -2.0, 1.0]
    std, share, axes = principal_axes(x, return_axes=True)
    assert np.allclose(std, sd, rtol=0.01)
    assert abs(share - (9.0 + 1.0) / (9.0 + 1.0 + 0.09)) < 0.002
    assert np.all(np.abs(np.einsum("ij,ij->j", axes, Q)) > 0.999)
    std2, share2 = principal_axes(x)
    assert np.allclose(std2, std) and share2 == share
    with pytest.raises(ValueError):
        principal_axes(np.zeros((10, 2)))


def test_far_camera_rotation_gives_flat_distribution():
    """H 4.4: isotropic rotation noise about a frame 1.5 m away moves the tip perpendicular to the
    lever arm: two principal components carry ~all the variance, ratio >> 10."""
    cfg = {"type": "navigation_chain", "transforms": [
        {"name": "cam", "translation_mm": [0.0, 0.0, -1500.0], "rotation_std_deg": 0.05,
         "coupling": "per_point"},
        {"name": "tool"},
        {"name": "tip", "translation_mm": [0.0, 0.0, -150.0]}]}
    src = make(cfg)
    pts = np.zeros((1, 3))
    rng = np.random.default_rng(7)
    theta, xi = draws(src, pts, 20000, rng)
    e = src.exact_displacement(pts, theta, xi)[:, 0]
    std, share = principal_axes(e)
    assert share > 0.999 and std[1] / std[2] > 100
    assert np.allclose(std[:2], 1500 * 0.05 * DEG, rtol=0.03)


# --- segmentation ----------------------------------------------------------------------------------

def test_segmentation_boundary_shift():
    src = Segmentation(SegmentationConfig(type="segmentation", sigma_mm=0.2, mean_mm=0.05), CTX)
    assert src.has_boundary_shift and src.shared_dim == 0 and not src.has_point_terms
    assert src.coupling == "shared"
    b = src.draw_boundary_shift(np.random.default_rng(8), 50000)
    assert b.shape == (50000,)
    assert abs(b.mean() - 0.05) < 0.005 and abs(b.std() - 0.2) < 0.005
    pts = cube(4)
    assert src.shared_sensitivity(pts).shape == (4, 3, 0) and src.point_terms(pts) == []
    with pytest.raises(ValidationError):
        SegmentationConfig(type="segmentation", sigma_mm=-0.1)
    with pytest.raises(ValidationError):
        SegmentationConfig(type="segmentation", sigma_mm=0.1, sigmaa=1)
