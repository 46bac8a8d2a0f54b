"""Rigid registration and Fitzpatrick's TRE / FRE theory, checked against an independent Monte Carlo."""

import math

import numpy as np
import pytest

from margins.core.exceptions import InputError
from margins.core.pointreg import (
    check_fiducials,
    expected_fre_rms,
    fle_from_fre_rms,
    predict_tre_rms,
    rigid_register,
    simulate_tre_rms,
    tre_covariance,
)
from margins.core.points import read_points_csv, write_points_csv

TRIALS = 30000


# --- an independent reference implementation (no margins code) ------------------------------

def _kabsch(moving, fixed):
    """Batched Umeyama: R, t with R m + t ~ f, det R = +1 (reference for the tests)."""
    cm, cf = moving.mean(1), fixed.mean(1)
    h = np.einsum("tni,tnj->tij", moving - cm[:, None], fixed - cf[:, None])
    u, _, vt = np.linalg.svd(h)
    s = np.ones((len(h), 3))
    s[:, 2] = np.sign(np.linalg.det(np.einsum("tji,tkj->tik", vt, u)))
    r = np.einsum("tji,tj,tkj->tik", vt, s, u)
    return r, cf - np.einsum("tij,tj->ti", r, cm)


def _mc_errors(fid, fle, targets, n, seed):
    """Errors (n, M, 3) at the targets of n registrations of perturbed onto true fiducials."""
    rng = np.random.default_rng(seed)
    moved = fid + rng.standard_normal((n, len(fid), 3)) * fle / math.sqrt(3)
    r, t = _kabsch(moved, np.broadcast_to(fid, moved.shape))
    return np.einsum("tij,mj->tmi", r, targets) + t[:, None] - targets


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


# A roughly centred, compact set (skull-mounted markers around the ear) ...
CENTRED = np.array([[-40.0, -30, -20], [45, -25, -15], [35, 40, -10], [-30, 35, 25], [5, 0, 45], [0, -45, 30]])
# ... and an elongated, flat, rotated set far from the origin (anisotropic layout, not centred).
ANISO = (np.array([[-60.0, -8, -2], [-20, 10, 3], [25, -12, 1], [65, 6, -3], [0, 0, 4]])
         @ _rotation(3).T + np.array([120.0, -40, 60]))


def _targets(fid):
    c = fid.mean(0)
    _, _, vt = np.linalg.svd(fid - c)
    return np.array([c, c + [10.0, -5, 8],                      # at / near the centroid
                     fid[0] + [3.0, 2, -1],                     # next to a fiducial
                     c + 150 * vt[0], c + 120 * vt[2],          # far, along the principal axes
                     c + [100.0, 100, -100], [0.0, 0, 0]])      # far off-axis; the frame origin


@pytest.mark.parametrize("fid", [CENTRED, ANISO], ids=["centred", "anisotropic"])
def test_predicted_tre_matches_monte_carlo(fid):
    targets = _targets(fid)
    fle = 0.4
    mc = np.sqrt((_mc_errors(fid, fle, targets, TRIALS, 1) ** 2).sum(-1).mean(0))
    pred = predict_tre_rms(fid, fle, targets)
    assert np.max(np.abs(pred / mc - 1)) < 0.03
    assert np.linalg.norm(targets[3] - fid.mean(0)) > 100        # really far targets were tested


def test_axes_through_the_origin_would_fail():
    """The test above is decisive: axes through the frame origin (not the centroid) miss by far."""
    fid, targets = ANISO, _targets(ANISO)
    mc = np.sqrt((_mc_errors(fid, 0.4, targets, TRIALS, 2) ** 2).sum(-1).mean(0))
    _, _, vt = np.linalg.svd(fid - fid.mean(0))
    along_t, along_f = targets @ vt.T, fid @ vt.T
    d2 = (targets ** 2).sum(1, keepdims=True) - along_t ** 2
    f2 = ((fid ** 2).sum(1, keepdims=True) - along_f ** 2).mean(0)
    wrong = np.sqrt(0.16 / len(fid) * (1 + (d2 / f2).sum(1) / 3))
    assert np.max(np.abs(wrong / mc - 1)) > 0.2


def test_library_simulation_matches_reference_and_prediction():
    targets = _targets(ANISO)
    sim = simulate_tre_rms(ANISO, 0.3, targets, TRIALS, np.random.default_rng(5))
    assert np.max(np.abs(sim / predict_tre_rms(ANISO, 0.3, targets) - 1)) < 0.03


@pytest.mark.parametrize("n_fid", [4, 6, 10])
def test_expected_fre(n_fid):
    rng = np.random.default_rng(n_fid)
    fid = rng.uniform(-50, 50, (n_fid, 3))
    fle = 0.5
    moved = fid + rng.standard_normal((20000, n_fid, 3)) * fle / math.sqrt(3)
    r, t = _kabsch(moved, np.broadcast_to(fid, moved.shape))
    res = np.einsum("tij,tnj->tni", r, moved) + t[:, None] - fid
    fre2 = (res ** 2).sum(-1).mean(-1).mean()
    assert fre2 / expected_fre_rms(n_fid, fle) ** 2 == pytest.approx(1.0, abs=0.02)
    assert (1 - 2 / n_fid) == pytest.approx(expected_fre_rms(n_fid, 1.0) ** 2)
    assert fle_from_fre_rms(expected_fre_rms(n_fid, fle), n_fid) == pytest.approx(fle)


def test_covariance_trace_and_shape():
    rng = np.random.default_rng(7)
    for fid in (CENTRED, ANISO, rng.normal(0, 30, (3, 3)) + 50):
        targets = rng.normal(0, 100, (20, 3))
        cov = tre_covariance(fid, 0.35, targets)
        assert cov.shape == (20, 3, 3)
        assert np.allclose(cov, np.swapaxes(cov, 1, 2))
        assert np.allclose(np.trace(cov, axis1=1, axis2=2), predict_tre_rms(fid, 0.35, targets) ** 2,
                           rtol=1e-10)


def test_covariance_matches_monte_carlo():
    targets = _targets(ANISO)[[0, 3, 5]]
    e = _mc_errors(ANISO, 0.4, targets, TRIALS, 9)
    cov = tre_covariance(ANISO, 0.4, targets)
    for m in range(len(targets)):
        emp = np.cov(e[:, m].T)
        assert np.linalg.norm(emp - cov[m]) / np.linalg.norm(cov[m]) < 0.04


def test_anisotropic_fle_covariance_matches_monte_carlo():
    rng = np.random.default_rng(11)
    c = np.stack([np.diag([0.01, 0.04, 0.09]) for _ in ANISO])
    c[0] = [[0.05, 0.02, 0], [0.02, 0.05, 0], [0, 0, 0.01]]
    targets = _targets(ANISO)
    moved = ANISO + np.einsum("nij,tnj->tni", np.linalg.cholesky(c), rng.standard_normal((TRIALS, len(ANISO), 3)))
    r, t = _kabsch(moved, np.broadcast_to(ANISO, moved.shape))
    e = np.einsum("tij,mj->tmi", r, targets) + t[:, None] - targets
    pred = np.sqrt(np.trace(tre_covariance(ANISO, 0.0, targets, fle_covariance=c), axis1=1, axis2=2))
    assert np.max(np.abs(pred / np.sqrt((e ** 2).sum(-1).mean(0)) - 1)) < 0.03


def test_rigid_register_recovers_transform_and_batches():
    rng = np.random.default_rng(0)
    moving = rng.normal(0, 40, (7, 3))
    rs = np.stack([_rotation(s) for s in range(5)])
    ts = rng.normal(0, 50, (5, 3))
    fixed = np.einsum("bij,nj->bni", rs, moving) + ts[:, None]
    r, t = rigid_register(np.broadcast_to(moving, fixed.shape), fixed)
    assert np.allclose(r, rs, atol=1e-12) and np.allclose(t, ts, atol=1e-10)
    r1, t1 = rigid_register(moving, fixed[2])
    assert np.allclose(r1, rs[2], atol=1e-12) and np.allclose(t1, ts[2], atol=1e-10)


def test_rigid_register_never_reflects():
    rng = np.random.default_rng(1)
    moving = rng.normal(0, 40, (6, 3))
    mirrored = moving * [1, 1, -1]               # best orthogonal fit is a reflection
    r, _ = rigid_register(moving, mirrored)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("pts, words", [
    ([[0, 0, 0], [1, 0, 0]], "at least 3"),
    ([[0, 0, 0], [10, 0, 0], [20, 0, 0], [-5, 0, 0]], "collinear"),
    ([[0, 0, 0], [10, 10, 10], [20, 20, 20 + 1e-6]], "collinear"),
    ([[1, 1, 1]] * 4, "collinear"),
    ([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]], "non-finite"),
    ([[0, 0], [1, 0], [0, 1]], "N x 3"),
])
def test_check_fiducials_refuses(pts, words):
    with pytest.raises(InputError) as exc:
        check_fiducials(pts, "fid.csv")
    assert "fid.csv" in str(exc.value) and words in str(exc.value)


def test_check_fiducials_accepts_three_in_a_plane():
    out = check_fiducials([[0, 0, 0], [50, 0, 0], [0, 1, 0]], "f")
    assert out.shape == (3, 3)


# --- CSV --------------------------------------------------------------------------------------

def test_read_points_csv_round_trip(tmp_path):
    p = tmp_path / "pts.csv"
    write_points_csv(p, [[1.5, 2, 3], [4, 5, -6.25]], ["a", "b"])
    names, pts = read_points_csv(p)
    assert names == ["a", "b"] and np.array_equal(pts, [[1.5, 2, 3], [4, 5, -6.25]])
    q = tmp_path / "plain.csv"
    q.write_text("Z, X ,y\n\n3,1,2\n6,4,5\n")
    names, pts = read_points_csv(q)
    assert names == ["1", "2"] and np.array_equal(pts, [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize("text, words", [
    ("x,y\n1,2\n", "missing column(s) z"),
    ("name,x,y,z\na,1,2,3\nb,1,oops,3\n", "line 3, column y: 'oops' is not a number"),
    ("x,y,z\n1,2,3\n1,2\n", "line 3: has 2 fields"),
    ("x,y,z\n1,2,inf\n", "line 2, column z"),
    ("x,y,z\n", "no points"),
    ("", "empty file"),
])
def test_read_points_csv_errors(tmp_path, text, words):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError) as exc:
        read_points_csv(p)
    assert str(p) in str(exc.value) and words in str(exc.value)


def test_read_points_csv_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_points_csv(tmp_path / "nope.csv")
