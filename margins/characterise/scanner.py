"""Scanner geometric fidelity from phantom scans (docs/method.md; Dillon et al. 2016, section 3.1
and appendix A).

Per scan: demean the known sphere centres X and their localised centres Y, fit the affine T with
Y~ = T X~ in least squares, factor T = A R (polar; A symmetric positive definite: the stretch),
p_d = max_i |Lambda_i - 1| over the singular values of T (D 17). Over scans: the characteristic
A_c = mean of A, its entrywise std, p_d mean / std. Then every scan is rectified, Y_r = A_c^-1 Y~,
registered rigidly to X~, and the pooled FRE gives FLE = FRE sqrt(N / (N - 2)).

Points correspond by row: row i of every scan is sphere i of the phantom.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg

from margins.core.exceptions import InputError
from margins.core.pointreg import fle_from_fre_rms, fre_rms

# D Appendix A: 4 x 4 x 4 titanium spheres, 59.27 mm apart in x and y, 50.8 mm in z.
PHANTOM_SHAPE = (4, 4, 4)
PHANTOM_SPACING_MM = (59.27, 59.27, 50.8)


def phantom_points(shape=PHANTOM_SHAPE, spacing_mm=PHANTOM_SPACING_MM) -> tuple[list[str], np.ndarray]:
    """Names and sphere centres (mm, centred at 0) of the seed's grid phantom.

    The seed gives 59.27 / 59.27 / 50.8 mm as the separation of neighbouring spheres (a head-sized
    177.8 x 177.8 x 152.4 mm grid); pass other `spacing_mm` for another phantom."""
    axes = [(np.arange(n) - (n - 1) / 2.0) * s for n, s in zip(shape, spacing_mm, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = np.stack(np.meshgrid(*[np.arange(n) + 1 for n in shape], indexing="ij"), -1).reshape(-1, 3)
    names = [f"s{i}-{j}-{k}" for i, j, k in idx]
    return names, grid


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation matrix (normalised Gaussian quaternion)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def simulate_scan(points, A, rng: np.random.Generator, fle: float, rotation=None,
                  offset_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Localised sphere centres of one simulated scan: y = A R x + offset + noise.

    A: the scanner's stretch (3x3); rotation: the phantom's pose R (random if None); fle: RMS
    localisation error (isotropic, per-axis std fle / sqrt 3)."""
    x = np.asarray(points, dtype=float)
    r = random_rotation(rng) if rotation is None else np.asarray(rotation, dtype=float)
    noise = rng.standard_normal(x.shape) * (fle / math.sqrt(3.0))
    return x @ (np.asarray(A, dtype=float) @ r).T + np.asarray(offset_mm, dtype=float) + noise


@dataclass
class ScanFit:
    """Affine fit of one scan: Y~ = T X~, T = A R."""

    T: np.ndarray
    A: np.ndarray
    R: np.ndarray
    p_d: float


def fit_scan(phantom, scan, source: str = "scan") -> ScanFit:
    """Least-squares affine T of the demeaned points and its polar decomposition T = A R."""
    x = np.asarray(phantom, dtype=float)
    y = np.asarray(scan, dtype=float)
    if y.shape != x.shape:
        raise InputError(source, f"has {len(y)} points, the phantom has {len(x)} (rows must "
                                 f"correspond one to one)")
    xt, yt = x - x.mean(0), y - y.mean(0)
    tt, *_ = np.linalg.lstsq(xt, yt, rcond=None)                   # yt ~ xt @ T^T
    t = tt.T
    if np.linalg.det(t) <= 0:
        raise InputError(source, "the scan is a mirror image of the phantom (det T <= 0): check "
                                 "the axis conventions (LPS vs RAS) and the point order")
    r, a = scipy.linalg.polar(t, side="left")                      # t = a @ r
    a = (a + a.T) / 2.0
    sv = np.linalg.eigvalsh(a)
    return ScanFit(T=t, A=a, R=r, p_d=float(np.max(np.abs(sv - 1.0))))


def scanner_report(phantom, scans, sources=None, phantom_source: str = "phantom") -> dict:
    """JSON-ready scanner statistics of phantom scans.

    Keys: scans (each A, p_d, fre_rms_mm after rectification), characteristic_A, A_std (entrywise,
    ddof 1; None for a single scan: one scan shows no spread), p_d_mean, p_d_std (None likewise),
    fle_rms_mm (pooled over the scans).
    sources / phantom_source: names of the scans / phantom for error messages."""
    x = np.asarray(phantom, dtype=float)
    sources = list(sources) if sources is not None else [f"scan {i + 1}" for i in range(len(scans))]
    if len(scans) == 0:
        raise ValueError("no scans")
    if len(x) < 4 or np.linalg.matrix_rank(x - x.mean(0)) < 3:
        raise InputError(phantom_source, "the phantom needs at least 4 points that are not coplanar "
                                         "(an affine fit needs a 3-D layout)")
    fits = [fit_scan(x, y, src) for y, src in zip(scans, sources, strict=True)]
    a_all = np.stack([f.A for f in fits])
    a_c = a_all.mean(axis=0)
    spread = len(fits) > 1
    pd = np.array([f.p_d for f in fits])
    xt = x - x.mean(0)
    a_inv = np.linalg.inv(a_c)
    fre = []
    for y in scans:
        yr = (np.asarray(y, float) - np.mean(y, axis=0)) @ a_inv.T   # Y_r = A_c^-1 Y~
        fre.append(float(fre_rms(yr, xt)))
    fre_pooled = math.sqrt(float(np.mean(np.square(fre))))
    return {
        "scans": [{"A": f.A.tolist(), "p_d": f.p_d, "fre_rms_mm": e} for f, e in zip(fits, fre, strict=True)],
        "characteristic_A": a_c.tolist(),
        "A_std": a_all.std(axis=0, ddof=1).tolist() if spread else None,
        "p_d_mean": float(pd.mean()),
        "p_d_std": float(pd.std(ddof=1)) if spread else None,
        "fle_rms_mm": fle_from_fre_rms(fre_pooled, len(x)),
    }


def _matrix_yaml(m, indent: str) -> str:
    return "\n".join(f"{indent}- [{', '.join(f'{v:.8f}' for v in row)}]" for row in m)


def budget_snippet(rep: dict, phantom: Path, scans: list[Path]) -> str:
    """A budget `sources:` list with the `image_distortion` block of a scanner report."""
    return "\n".join([
        f"# image distortion measured by `margin scanner` on {len(scans)} scan(s) of {Path(phantom).name}",
        f"# localisation error of the spheres: FLE {rep['fle_rms_mm']:.4f} mm RMS "
        f"(use as fle_rms_mm of the registration source)",
        "sources:",
        "  - type: image_distortion",
        "    mode: rectified",
        "    characteristic_A:",
        _matrix_yaml(rep["characteristic_A"], "      "),
        "    A_std:",
        _matrix_yaml(rep["A_std"], "      "),
        "    fiducials: fiducials.csv        # EDIT: the registration fiducials (or centre_mm: [x, y, z])",
        f"    # fle_rms_mm: {rep['fle_rms_mm']:.4f}          # for the registration source",
        "",
    ])


def write_budget_snippet(rep: dict, phantom: Path, scans: list[Path], budget_out: Path) -> None:
    """Write `budget_snippet` to `budget_out`; a write error is an InputError naming the file. Refused
    (nothing written) without a spread: a rectified budget's A_std needs two scans or more."""
    if rep["A_std"] is None:
        raise InputError(str(budget_out), f"the scan-to-scan spread (A_std) needs at least 2 scans, {len(scans)} "
                                          "given: nothing written", param="budget_out")
    try:
        Path(budget_out).write_text(budget_snippet(rep, phantom, scans), encoding="utf-8")
    except OSError as exc:
        raise InputError(budget_out, f"cannot write: {exc.strerror or exc}", param="budget_out") from None
