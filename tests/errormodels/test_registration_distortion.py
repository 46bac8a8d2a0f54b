"""The `registration` and `image_distortion` error sources behind the ErrorSource interface."""

import json
import math

import numpy as np
import pydantic
import pytest

from errormodels import source_types
from errormodels.base import SourceContext
from margins.core.exceptions import InputError
from margins.core.pointreg import predict_tre_rms, tre_covariance
from margins.core.points import write_points_csv

FID = np.array([[-40.0, -30, -20], [45, -25, -15], [35, 40, -10], [-30, 35, 25], [5, 0, 45]]) + [60, -20, 100]
POINTS = np.array([FID.mean(0), FID.mean(0) + [20, 10, -5], FID[2] + 5, [0.0, 0, 0], FID.mean(0) + [150, -60, 40]])


def make(block, base_dir="."):
    cls = source_types()[block["type"]]
    return cls(cls.Config.model_validate(block), SourceContext(grid=None, base_dir=base_dir))


def reg_block(**kw):
    return {"type": "registration", "fiducials": FID.tolist(), "fle_rms_mm": 0.3, **kw}


# --- registration ---------------------------------------------------------------------------

def test_linear_form_equals_transformed_points():
    src = make(reg_block())
    assert src.shared_dim == 12 and src.coupling == "shared"
    theta = src.draw_shared(np.random.default_rng(4), 200)
    r, t = src.draw_transforms(np.random.default_rng(4), 200)
    assert np.allclose(np.einsum("tij,tkj->tik", r, r), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)
    direct = np.einsum("tij,pj->tpi", r, POINTS) + t[:, None] - POINTS
    linear = np.einsum("pim,tm->tpi", src.shared_sensitivity(POINTS), theta)
    assert np.max(np.abs(linear - direct)) < 1e-12
    assert np.max(np.abs(src.exact_displacement(POINTS, theta, []) - direct)) < 1e-12


def test_simulated_rms_matches_fitzpatrick():
    src = make(reg_block())
    theta = src.draw_shared(np.random.default_rng(1), 30000)
    e = np.einsum("pim,tm->tpi", src.shared_sensitivity(POINTS), theta)
    rms = np.sqrt((e ** 2).sum(-1).mean(0))
    assert np.max(np.abs(rms / predict_tre_rms(FID, 0.3, POINTS) - 1)) < 0.03


def test_anisotropic_fle_sigma_matches_first_order_covariance():
    sigma = [0.05, 0.1, 0.3]
    src = make({"type": "registration", "fiducials": FID.tolist(), "fle_sigma_mm": sigma})
    theta = src.draw_shared(np.random.default_rng(2), 30000)
    e = np.einsum("pim,tm->tpi", src.shared_sensitivity(POINTS), theta)
    cov = tre_covariance(FID, 0.0, POINTS, fle_covariance=np.diag(np.square(sigma)))
    pred = np.sqrt(np.trace(cov, axis1=1, axis2=2))
    assert np.max(np.abs(np.sqrt((e ** 2).sum(-1).mean(0)) / pred - 1)) < 0.03
    assert src.fle_rms_mm == pytest.approx(math.sqrt(sum(s * s for s in sigma)))


def test_tre_gaussian_is_per_point_with_predicted_covariance():
    src = make(reg_block(method="tre_gaussian"))
    assert src.shared_dim == 0 and src.coupling == "per_point"
    (term,) = src.point_terms(POINTS)
    assert term.family == "normal" and term.L.shape == (len(POINTS), 3, 3)
    cov = term.L @ np.swapaxes(term.L, 1, 2)
    assert np.allclose(np.trace(cov, axis1=1, axis2=2), predict_tre_rms(FID, 0.3, POINTS) ** 2, rtol=1e-10)
    assert np.allclose(cov, tre_covariance(FID, 0.3, POINTS), rtol=1e-10, atol=1e-15)


def test_fiducials_from_csv_relative_to_budget(tmp_path):
    write_points_csv(tmp_path / "fid.csv", FID)
    src = make({"type": "registration", "fiducials": "fid.csv", "fle_rms_mm": 0.3}, base_dir=tmp_path)
    assert np.array_equal(src.fiducials, FID)
    write_points_csv(tmp_path / "line.csv", [[0, 0, 0], [10, 0, 0], [20, 0, 0]])
    with pytest.raises(InputError) as exc:
        make({"type": "registration", "fiducials": "line.csv", "fle_rms_mm": 0.3}, base_dir=tmp_path)
    assert "line.csv" in str(exc.value) and "collinear" in str(exc.value)
    with pytest.raises(InputError, match="fle_covariance"):
        make({"type": "registration", "fiducials": "fid.csv", "fle_covariance": [np.eye(3).tolist()] * 2},
             base_dir=tmp_path)


@pytest.mark.parametrize("change, words", [
    ({"fiducials": [[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]}, "collinear"),
    ({"fiducials": [[0, 0, 0], [1, 0, 0]]}, "at least 3"),
    ({"fle_rms_mm": -0.1}, "fle_rms_mm"),
    ({"fle_rms_mm": float("nan")}, "fle_rms_mm"),
    ({"fle_sigma_mm": [0.1, 0.1, 0.1]}, "exactly one"),
    ({"fle_rms_mm": None}, "exactly one"),
    ({"fle_rms_mm": None, "fle_sigma_mm": [0.1, -0.1, 0.1]}, "fle_sigma_mm"),
    ({"fle_rms_mm": None, "fle_covariance": [np.eye(3).tolist()] * 2}, "one per fiducial"),
    ({"fle_rms_mm": None, "fle_covariance": [(-np.eye(3)).tolist()] * 5}, "semidefinite"),
    ({"method": "exact"}, "method"),
    ({"fle": 0.3}, "fle"),
])
def test_registration_config_errors(change, words):
    block = {k: v for k, v in {**reg_block(), **change}.items() if v is not None}
    with pytest.raises(pydantic.ValidationError) as exc:
        source_types()["registration"].Config.model_validate(block)
    assert words in str(exc.value)


# --- image distortion -----------------------------------------------------------------------

A = np.array([[1.004, 0.001, -0.0005], [0.001, 0.997, 0.0007], [-0.0005, 0.0007, 1.002]])
STD = np.array([[2e-4, 1e-4, 5e-5], [1e-4, 3e-4, 8e-5], [5e-5, 8e-5, 1e-4]])


def dist_block(**kw):
    return {"type": "image_distortion", "mode": "unknown", "A_mean": A.tolist(),
            "A_std": np.zeros((3, 3)).tolist(), "centre_mm": [0, 0, 0], **kw}


def _field(src, theta, points):
    return np.einsum("pim,tm->tpi", src.shared_sensitivity(points), theta)


def test_known_stretch_reproduces_field_exactly():
    src = make(dist_block())
    theta = src.draw_shared(np.random.default_rng(0), 3)
    e = _field(src, theta, POINTS)
    assert np.max(np.abs(POINTS + e - POINTS @ A.T)) < 1e-12            # p* = A p
    src = make(dist_block(centre_mm=None, fiducials=FID.tolist()))
    e = _field(src, src.draw_shared(np.random.default_rng(0), 2), POINTS)
    c = FID.mean(0)
    assert np.max(np.abs(e - (POINTS - c) @ (A - np.eye(3)).T)) < 1e-12  # about the centroid


def test_rectified_is_inverse_times_perturbed():
    src = make({"type": "image_distortion", "mode": "rectified", "characteristic_A": A.tolist(),
                "A_std": STD.tolist(), "fiducials": FID.tolist()})
    n = 20000
    a_i = src.draw_matrices(np.random.default_rng(3), n)
    theta = src.draw_shared(np.random.default_rng(3), n)
    assert np.array_equal(a_i, np.swapaxes(a_i, 1, 2))                  # symmetric
    assert np.allclose(a_i.std(0), STD, rtol=0.05) and np.allclose(a_i.mean(0), A, atol=1e-5)
    pt = POINTS - FID.mean(0)
    expected = np.einsum("ij,tjk,pk->tpi", np.linalg.inv(A), a_i, pt) - pt   # p* - p~ (D 3)
    assert np.max(np.abs(_field(src, theta, POINTS) - expected)) < 1e-12
    zero = make({"type": "image_distortion", "mode": "rectified", "characteristic_A": A.tolist(),
                 "A_std": np.zeros((3, 3)).tolist(), "centre_mm": [1, 2, 3]})
    assert np.max(np.abs(_field(zero, zero.draw_shared(np.random.default_rng(0), 5), POINTS))) < 1e-12


def test_unknown_mode_draws_population():
    src = make(dist_block(A_std=STD.tolist()))
    a_c = src.draw_matrices(np.random.default_rng(5), 20000)
    assert np.allclose(a_c.std(0), STD, rtol=0.05) and np.allclose(a_c.mean(0), A, atol=1e-5)
    theta = src.draw_shared(np.random.default_rng(5), 20000)
    e = _field(src, theta, POINTS[:1] + [100, 0, 0])
    assert np.allclose(e.mean(0), (A - np.eye(3)) @ [100, 0, 0] + (A - np.eye(3)) @ POINTS[0], atol=2e-3)


def test_scanner_file(tmp_path):
    (tmp_path / "scanner.json").write_text(json.dumps({"characteristic_A": A.tolist(), "A_std": STD.tolist(),
                                                       "fle_rms_mm": 0.2}))
    src = make({"type": "image_distortion", "mode": "rectified", "scanner": "scanner.json",
                "centre_mm": [0, 0, 0]}, base_dir=tmp_path)
    assert np.array_equal(src.A_mean, A) and np.array_equal(src.A_std, STD)
    (tmp_path / "bad.json").write_text(json.dumps({"characteristic_A": A.tolist()}))
    with pytest.raises(InputError, match="bad.json.*A_std"):
        make({"type": "image_distortion", "mode": "unknown", "scanner": "bad.json", "centre_mm": [0, 0, 0]},
             base_dir=tmp_path)


@pytest.mark.parametrize("change, words", [
    ({"A_std": (-STD).tolist()}, "A_std must be >= 0"),
    ({"A_std": [[1e-4, 2e-4, 0], [0, 1e-4, 0], [0, 0, 1e-4]]}, "A_std must be symmetric"),
    ({"A_mean": [[1, 0, 0], [0, 1, 0]]}, "A_mean"),
    ({"A_mean": [[1, 0, 0], [0, float("nan"), 0], [0, 0, 1]]}, "A_mean must be finite"),
    ({"A_mean": (-np.eye(3)).tolist()}, "positive definite"),
    ({"fiducials": FID.tolist()}, "give one of fiducials (the registration fiducials) or centre_mm"),
    ({"A_mean": None}, "needs A_mean"),
    ({"characteristic_A": A.tolist()}, "characteristic_A does not apply"),
    ({"scanner": "s.json"}, "both inline and by scanner"),
    ({"mode": "corrected"}, "mode"),
])
def test_distortion_config_errors(change, words):
    block = {k: v for k, v in {**dist_block(), **change}.items() if v is not None}
    with pytest.raises(pydantic.ValidationError) as exc:
        source_types()["image_distortion"].Config.model_validate(block)
    assert words in str(exc.value)
