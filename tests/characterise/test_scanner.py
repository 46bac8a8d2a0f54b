"""Scanner fidelity: recovery of a known stretch A from simulated phantom scans."""

import math

import numpy as np
import pytest

from margins.characterise.scanner import fit_scan, phantom_points, random_rotation, scanner_report, simulate_scan
from margins.core.exceptions import InputError

# A symmetric positive definite stretch with off-diagonal shear, p_d ~ 0.37 %.
A_TRUE = np.array([[1.0030, 0.0008, -0.0005],
                   [0.0008, 0.9975, 0.0004],
                   [-0.0005, 0.0004, 1.0012]])
PD_TRUE = float(np.max(np.abs(np.linalg.eigvalsh(A_TRUE) - 1)))


def test_phantom_layout():
    names, x = phantom_points()
    assert x.shape == (64, 3) and len(set(names)) == 64
    assert np.allclose(x.mean(0), 0)
    assert np.allclose(x.max(0) - x.min(0), [3 * 59.27, 3 * 59.27, 3 * 50.8])
    for axis, step in enumerate((59.27, 59.27, 50.8)):
        assert np.allclose(np.diff(np.unique(x[:, axis])), step)


def test_noise_free_fit_is_exact():
    _, x = phantom_points()
    rng = np.random.default_rng(0)
    r = random_rotation(rng)
    y = simulate_scan(x, A_TRUE, rng, 0.0, rotation=r, offset_mm=[12, -40, 7])
    fit = fit_scan(x, y)
    assert np.allclose(fit.A, A_TRUE, atol=1e-12) and np.allclose(fit.R, r, atol=1e-12)
    assert np.allclose(fit.T, A_TRUE @ r, atol=1e-12)
    assert fit.p_d == pytest.approx(PD_TRUE, abs=1e-12)
    rep = scanner_report(x, [y, y])
    assert rep["fle_rms_mm"] < 1e-9 and np.allclose(rep["A_std"], 0, atol=1e-12)


def test_p_d_is_largest_relative_length_change():
    _, x = phantom_points()
    fit = fit_scan(x, simulate_scan(x, np.diag([1.003, 0.998, 1.0]), np.random.default_rng(1), 0.0))
    assert fit.p_d == pytest.approx(0.003, abs=1e-12)


def test_recovers_known_stretch_from_noisy_scans():
    _, x = phantom_points()
    rng = np.random.default_rng(42)
    fle = 0.15
    scans = [simulate_scan(x, A_TRUE, rng, fle, offset_mm=rng.normal(0, 20, 3)) for _ in range(8)]
    rep = scanner_report(x, scans)
    assert set(rep) == {"scans", "characteristic_A", "A_std", "p_d_mean", "p_d_std", "fle_rms_mm"}
    assert np.max(np.abs(np.array(rep["characteristic_A"]) - A_TRUE)) < 3e-4
    assert abs(rep["p_d_mean"] - PD_TRUE) < 3e-4
    assert max(abs(s["p_d"] - PD_TRUE) for s in rep["scans"]) < 8e-4      # one scan: noisier
    assert rep["fle_rms_mm"] == pytest.approx(fle, rel=0.2)
    # the between-scan spread of A is the estimation noise: ~ sigma / sqrt(sum x^2) per entry
    expected_std = fle / math.sqrt(3) / math.sqrt((x ** 2).sum(0).mean())
    assert np.max(rep["A_std"]) < 3 * expected_std
    for s in rep["scans"]:
        assert np.allclose(s["A"], np.array(s["A"]).T)
        assert s["fre_rms_mm"] == pytest.approx(fle * math.sqrt(1 - 2 / 64), rel=0.25)


def test_mirrored_and_mismatched_scans_are_refused():
    _, x = phantom_points()
    y = simulate_scan(x, A_TRUE, np.random.default_rng(3), 0.1)
    with pytest.raises(InputError, match="scan2.csv.*mirror"):
        scanner_report(x, [y, y * [1, 1, -1]], ["scan1.csv", "scan2.csv"])
    with pytest.raises(InputError, match="scan1.csv.*63 points"):
        scanner_report(x, [y[:-1]], ["scan1.csv"])
    with pytest.raises(InputError, match="ph.csv.*coplanar"):
        scanner_report(x[:16], [y[:16]], ["s.csv"], "ph.csv")
