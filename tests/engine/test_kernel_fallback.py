"""The kernel: the numpy fallback against numba (bit-identical), and the quality of the draws."""

import math

import numba
import numpy as np
import pytest
from scipy import stats

from errormodels.base import mount_transfer
from margins.case.settings import Settings
from margins.engine import draws as D
from margins.engine import hashing as H
from margins.engine import kernel as K
from margins.engine import streams
from margins.engine.bounds import point_parts
from margins.engine.cells import signed_distance
from margins.engine.culling import Candidates, all_trials
from margins.engine.draws import NormalSlots
from margins.engine.growth import grow
from margins.engine.hashing import voxel_keys
from tests import synth

NORMAL, UNIFORM, SIGN, SPHERE, MOUNT = K.NORMAL, K.UNIFORM, K.SIGN, K.SPHERE, K.MOUNT


def keys(n, source=0):
    return np.array([streams.column_key(source, 0, c) for c in range(n)], dtype=np.uint64)


def bits(a):
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


# --- a small crop with every family and points leaving it ------------------------------------------
def kernel_case(seed=0, T=1300, extrude=((True, False), (False, False), (False, True)), zero_thresh=False):
    rng = np.random.default_rng(seed)
    shape = (11, 9, 13)
    spacing = np.array([0.4, 0.3, 0.5])
    g = np.indices(shape).transpose(1, 2, 3, 0) * spacing
    centre = np.array([0.0, 1.2, 5.9])                 # touches the low x face and the high z face
    structure = np.linalg.norm(g - centre, axis=-1) <= 1.5
    idx = np.argwhere(np.ones(shape, dtype=bool))[::7].astype(float)
    P = len(idx)
    vids = (np.arange(P, dtype=np.uint64) * np.uint64(13) + np.uint64(5))
    fam = np.array([NORMAL, NORMAL, NORMAL, UNIFORM, UNIFORM, SIGN, SPHERE, SPHERE, SPHERE, NORMAL])
    d, m = len(fam), 4
    Gi = rng.normal(0, 1.2, (P, 3, m))
    Li = rng.normal(0, 0.8, (P, 3, d))
    Li[:, 1, 0] = 0.0                                  # zeros take the skip path
    Li[::2, :, 4] = 0.0
    theta = rng.normal(size=(T, m))
    thresh = np.zeros(T) if zero_thresh else rng.uniform(-0.2, 0.4, T)
    if not zero_thresh:
        thresh[::5] = 0.0                              # the exact cell test on some trials
    return dict(idx=idx, vids=vids, Gi=Gi, theta=theta, Li=Li, fam=fam, colkey=keys(d),
                skey=np.uint64(streams.stream_key(3, "rank")), trial0=0, thresh=thresh,
                cells=structure.astype(np.uint8), sd=signed_distance(structure, spacing),
                spacing=spacing, extrude=np.array(extrude, dtype=bool))


def flagged(case, levels, pick):
    """Candidates of the (voxel, trial) pairs `pick` at exceedance `levels`, the exceedances
    flagged as the selection flags them (trial numbers from case['trial0'])."""
    slots = NormalSlots(case["fam"], case["colkey"])
    vkey = voxel_keys(case["vids"], case["skey"])
    T = pick.shape[1]
    full = all_trials(len(pick), (0, T), levels, slots, vkey, case["trial0"])
    if full.flag.size:
        flag = full.flag.reshape(len(pick), T)[pick]
    else:
        flag = np.zeros(int(pick.sum()), np.uint8)
    return Candidates(pick.sum(1).astype(np.int64), np.concatenate([[0], np.cumsum(pick.sum(1))[:-1]]),
                      np.nonzero(pick)[1].astype(np.int32), np.asarray(levels, np.int64), flag)


def run(case, kernel, shortcut=False, subset=None, levels=None, **over):
    """Damage (P, T); with `subset` only those (voxel, trial) pairs are candidates (the rest
    False), at exceedance `levels` (default 0: every pair drawn plainly). Every output mode is
    checked against the pairs on the way."""
    c = {**case, **over}
    P, T = len(c["idx"]), len(c["theta"])
    if subset is None and levels is None:
        cands, pick = all_trials(P, (0, T)), np.ones((P, T), bool)
    else:
        pick = np.ones((P, T), bool) if subset is None else subset
        cands = flagged(c, np.zeros(P, np.int64) if levels is None else levels, pick)
    bounds = None
    mount = c.get("mount")
    if shortcut:
        L_mm = c.get("L_env", c["Li"] * c["spacing"][None, :, None])
        bnn, normn, _ = point_parts(L_mm, c["fam"])
        bounds = (bnn, normn)
    args = (c["idx"], c["vids"], c["Gi"], c["theta"], c["Li"], c["fam"], c["colkey"], c["skey"], c["trial0"],
            c["thresh"], c["cells"], c["sd"], c["spacing"], c["extrude"], cands)
    out = K.damage_kernel(*args, K.PAIRS, kernel=kernel, bounds=bounds, mount=mount)
    full = np.zeros((P, T), bool)
    full[pick] = out
    assert np.array_equal(K.damage_kernel(*args, K.COUNTS, kernel=kernel, bounds=bounds, mount=mount), full.sum(1))
    assert np.array_equal(K.damage_kernel(*args, K.UNION, kernel=kernel, bounds=bounds, mount=mount), full.any(0))
    return full


def mount_case(seed=7, T=900):
    """kernel_case with its unit vector a 'mount' term: arms and forces per voxel, a per-trial
    compliance S_k = c_k S_0 (c_k in [0.4, 1]), so S_0 is the envelope."""
    case = kernel_case(seed, T=T)
    rng = np.random.default_rng(seed + 100)
    P = len(case["idx"])
    case["fam"] = np.where(case["fam"] == SPHERE, MOUNT, case["fam"])
    arms = np.concatenate([rng.uniform(-40, 40, (P, 3)), rng.uniform(5, 30, (P, 1))], axis=1)
    B = rng.normal(size=(6, 6)) * np.array([3e-3] * 3 + [6e-5] * 3)
    S0 = B @ B.T
    c = rng.uniform(0.4, 1.0, T)
    S = c[:, None, None] * S0
    minv = np.diag(1.0 / case["spacing"])
    case["mount"] = (arms, S.reshape(T, 36), minv)
    A = mount_transfer(arms[:, :3])
    C = rng.normal(0, 0.5, (P, 3, 3))                  # the term's own scale: a compliance (PSD), as
    L_own = C @ np.swapaxes(C, 1, 2)                   #   the envelope bound requires
    case["Li"][:, :, 6:9] = L_own / case["spacing"][None, :, None]
    L_mm = case["Li"] * case["spacing"][None, :, None]
    env = L_mm.copy()
    env[:, :, 6:9] += arms[:, 3, None, None] * np.einsum("pki,kl,plj->pij", A, S0, A)
    case["L_env"] = env
    case["mount_ref"] = (A, S, arms[:, 3], minv)
    return case


def displaced(case, levels=None):
    """Continuous crop indices of every (voxel, trial), from the documented linear form (and a
    mount term's A^T S_k A F u, written out independently)."""
    xi = K.point_draws(case["vids"], np.arange(len(case["theta"])), case["fam"], case["colkey"],
                       case["skey"], levels=levels)
    e = np.einsum("pim,tm->pti", case["Gi"], case["theta"]) + np.einsum("pid,tpd->pti", case["Li"], xi)
    if "mount_ref" in case:
        A, S, F, minv = case["mount_ref"]
        c = int(np.flatnonzero(case["fam"] == MOUNT)[0])
        u = xi[:, :, c:c + 3]
        mm = np.einsum("pki,tkl,plj,tpj->pti", A, S, A, u) * F[:, None, None]
        e = e + mm @ minv.T
    return case["idx"][:, None, :] + e


@pytest.mark.parametrize("seed,zero", [(0, False), (1, False), (2, True)])
@pytest.mark.slow
def test_numpy_fallback_gives_bit_identical_damage(seed, zero):
    """numba (with and without its early decisions) and numpy agree on every pair."""
    case = kernel_case(seed, zero_thresh=zero)
    q = displaced(case)
    n = np.array(case["sd"].shape) - 1
    # points leave the crop through extruded faces and through faces the structure does not touch
    assert (q[..., 0] < 0).mean() > 0.02 and (q[..., 2] > n[2]).mean() > 0.02       # extruded
    assert (q[..., 0] > n[0]).mean() > 0.02 and (q[..., 1] < 0).mean() > 0.02       # bounded
    a = run(case, "numba")
    b = run(case, "numpy")
    assert 0.05 < a.mean() < 0.95
    assert np.array_equal(a, b)
    assert np.array_equal(run(case, "numba", shortcut=True), a)
    # every face rule flips some decisions: the cases above really exercise them
    other = run(case, "numpy", extrude=~case["extrude"])
    assert not np.array_equal(a, other)
    assert np.array_equal(run(case, "numba", extrude=~case["extrude"], shortcut=True), other)


def onto_extruded_faces(q, case):
    """Tips moved onto the crop faces the structure is extruded through (as the kernel does)."""
    ext = case["extrude"]
    n = np.array(case["sd"].shape) - 1
    for ax in range(3):
        if ext[ax, 0]:
            q[..., ax] = np.maximum(q[..., ax], 0.0)
        if ext[ax, 1]:
            q[..., ax] = np.minimum(q[..., ax], n[ax])
    return q


@pytest.mark.slow
def test_exceedance_levels_bit_identical_in_both_kernels_and_the_draws():
    """Voxels at several exceedance levels (0: plain; 2: a quarter of the trials exceed; 12; 40):
    numba with and without early decisions and numpy agree on every pair, also on a scattered
    subset, and the damage is the cell membership of the tip displaced by point_draws at the same
    levels."""
    case = kernel_case(6, zero_thresh=True)
    P = len(case["idx"])
    levels = np.array([0, 2, 3, 12, 40])[np.arange(P) % 5]
    a = run(case, "numba", levels=levels)
    assert 0.05 < a.mean() < 0.95
    assert np.array_equal(a, run(case, "numpy", levels=levels))
    assert np.array_equal(a, run(case, "numba", shortcut=True, levels=levels))
    subset = np.random.default_rng(3).random(a.shape) < 0.4
    assert np.array_equal(run(case, "numba", shortcut=True, levels=levels, subset=subset), a & subset)
    q = onto_extruded_faces(displaced(case, levels), case)
    assert np.array_equal(a, synth.in_cells(case["cells"].astype(bool), q))
    # the level changes the draws (not their law): another arrangement gives other booleans
    assert not np.array_equal(a, run(case, "numba", levels=np.full(P, 7)))


@pytest.mark.slow
def test_mount_term_bit_identical_in_both_kernels_and_the_documented_form():
    """A 'mount' term (each trial's compliance on the unit vector): numba with and without its
    early decisions (bounded by the envelope) and numpy agree on every pair, and the damage is the
    membership of the tip displaced by the documented formula (threshold 0 trials)."""
    case = mount_case()
    a = run(case, "numba")
    assert 0.05 < a.mean() < 0.95
    assert np.array_equal(a, run(case, "numpy"))
    assert np.array_equal(a, run(case, "numba", shortcut=True))
    # the compliance matters: the same draws with S_k = S_0 in every trial change decisions
    arms, S, minv = case["mount"]
    same = run(case, "numba", mount=(arms, np.broadcast_to(S[:1], S.shape).copy(), minv))
    assert (same != a).sum() > 20
    zero = mount_case()
    zero["thresh"] = np.zeros(len(zero["theta"]))
    q = onto_extruded_faces(displaced(zero), zero)
    want = synth.in_cells(zero["cells"].astype(bool), q)
    got = run(zero, "numba", shortcut=True)
    # the formula's einsum and the kernel's sums round differently: a few pairs on a cell face
    assert (got != want).mean() < 1e-4 and got.mean() > 0.05


@pytest.mark.slow
def test_exact_cell_test_is_cell_membership():
    """Threshold 0: damage iff the tip lies in a labelled cell (independent lookup)."""
    case = kernel_case(5, zero_thresh=True)
    q = displaced(case)
    ext = case["extrude"]
    n = np.array(case["sd"].shape) - 1
    for a in range(3):                  # across an extruded face the tip moves onto the face
        if ext[a, 0]:
            q[..., a] = np.maximum(q[..., a], 0.0)
        if ext[a, 1]:
            q[..., a] = np.minimum(q[..., a], n[a])
    assert np.array_equal(run(case, "numba", shortcut=True), synth.in_cells(case["cells"].astype(bool), q))
    assert np.array_equal(run(case, "numpy"), synth.in_cells(case["cells"].astype(bool), q))


@pytest.mark.slow
def test_candidate_subsets_trial_offset_and_blocks():
    case = kernel_case(2, T=1300)
    full = run(case, "numba")
    rng = np.random.default_rng(1)
    subset = rng.random(full.shape) < 0.3              # scattered candidates: the gather path
    assert np.array_equal(run(case, "numba", subset=subset), full & subset)
    assert np.array_equal(run(case, "numba", subset=subset, shortcut=True), full & subset)
    s = 517                                            # not a multiple of the block
    part = run(case, "numba", theta=case["theta"][s:], thresh=case["thresh"][s:], trial0=s)
    assert np.array_equal(full[:, s:], part)
    assert np.array_equal(run(case, "numpy", theta=case["theta"][s:], thresh=case["thresh"][s:],
                              trial0=s), part)


def test_environment_variable_selects_the_kernel(monkeypatch):
    case = kernel_case(3, T=300)
    monkeypatch.setenv(K.ENV, "numpy")
    assert K.backend() == "numpy"
    a = run(case, None)
    monkeypatch.setenv(K.ENV, "numba")
    assert K.backend() == "numba"
    assert np.array_equal(a, run(case, None))
    monkeypatch.setenv(K.ENV, "fortran")
    with pytest.raises(ValueError, match="MARGIN_KERNEL"):
        K.backend()


def test_no_shared_part_and_thread_count():
    case = kernel_case(4, T=700)
    case["Gi"] = np.zeros((len(case["idx"]), 3, 0))
    case["theta"] = np.zeros((700, 0))
    a = run(case, "numba")
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        b = run(case, "numba")
    finally:
        numba.set_num_threads(old)
    assert np.array_equal(a, b) and np.array_equal(a, run(case, "numpy"))


def test_point_draws_are_bit_identical_in_both_kernels():
    fam = np.array([NORMAL, UNIFORM, SIGN, SPHERE, SPHERE, SPHERE, NORMAL])
    vids = np.arange(40, dtype=np.uint64) * np.uint64(977)
    trials = np.arange(5, 2005)
    for levels in (None, np.array([0, 2, 7, 40])[np.arange(40) % 4]):
        a = K.point_draws(vids, trials, fam, keys(7), 99, kernel="numba", levels=levels)
        b = K.point_draws(vids, trials, fam, keys(7), 99, kernel="numpy", levels=levels)
        assert np.array_equal(bits(a), bits(b))


@pytest.mark.slow
def test_engine_with_numpy_kernel_equals_numba(monkeypatch):
    grid = synth.cube_grid((20, 18, 22), (0.3, 0.3, 0.4))
    mask = synth.sphere(grid, 1.2)
    sources = [synth.gaussian([0.15, 0.1, 0.2], "shared", grid), synth.gaussian(0.06, "per_point", grid),
               synth.uniform([0.03, 0.0, 0.05], "per_point", grid)]
    model = synth.model(sources, seed=5)
    st = Settings(trials=300, validation_trials=600, seed=5, add_fraction=0.2)
    a = grow("m", mask, grid, model, [0.9], st)
    monkeypatch.setenv(K.ENV, "numpy")
    b = grow("m", mask, grid, model, [0.9], st)
    assert np.array_equal(a.margin, b.margin)
    assert a.history == b.history and a.validation == b.validation


# --- the elementary functions ----------------------------------------------------------------------
def ulps(a, ref):
    return np.max(np.abs(a - ref) / np.spacing(np.abs(ref)))


def test_log_sin_cos_are_within_an_ulp_or_two_of_libm():
    rng = np.random.default_rng(0)
    u = (rng.integers(0, 2 ** 52, 200_000, dtype=np.uint64).astype(np.float64) + 0.5) * 2.0 ** -52
    u[:1000] = (np.arange(1000) + 0.5) * 2.0 ** -52                 # the far tail
    u[1000:2000] = 1.0 - (np.arange(1000) + 0.5) * 2.0 ** -52       # next to 1
    assert ulps(H._log01_np(u), np.log(u)) <= 2
    a = rng.uniform(0, math.pi / 4, 200_000)
    assert ulps(H._sin_kernel(a), np.sin(a)) <= 2
    assert ulps(H._cos_kernel(a), np.cos(a)) <= 2
    h = H._mix_np(np.arange(200_000, dtype=np.uint64))
    c, s = H._cos_sin_np(h)
    w = ((h >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0 ** -53   # the same angle, in floats
    assert np.max(np.abs(c - np.cos(2 * np.pi * w))) < 2e-15
    assert np.max(np.abs(s - np.sin(2 * np.pi * w))) < 2e-15


# --- statistical quality of the draws --------------------------------------------------------------
LEVELS = (0, 2, 5, 12, 40)


@pytest.fixture(scope="module")
def many():
    """1.2e7 draws of each family: 4 normal columns, 3000 voxels at exceedance levels 0, 2, 5, 12
    and 40 in turn, 1000 trials, and the others."""
    fam = np.array([NORMAL, NORMAL, NORMAL, NORMAL, UNIFORM, SIGN, SPHERE, SPHERE, SPHERE])
    vids = np.arange(3000, dtype=np.uint64) * np.uint64(7919) + np.uint64(11)
    levels = np.array(LEVELS)[np.arange(3000) % len(LEVELS)]
    return K.point_draws(vids, np.arange(1000), fam, keys(len(fam), 2), streams.stream_key(1, "stop"), levels=levels)


def _check_standard_normal(flat):
    n = flat.size
    assert abs(flat.mean()) < 5 / math.sqrt(n)
    assert abs(flat.var() - 1) < 5 * math.sqrt(2 / n)
    assert abs(stats.skew(flat)) < 5 * math.sqrt(6 / n)
    assert abs(stats.kurtosis(flat)) < 5 * math.sqrt(24 / n)
    assert stats.kstest(flat[:1_000_000], "norm").pvalue > 1e-3
    for c in (3.0, 4.0, 5.0):
        p = 2 * stats.norm.sf(c)
        k = int((np.abs(flat) > c).sum())
        assert abs(k - n * p) < 4.5 * math.sqrt(n * p * (1 - p)) + 1, (c, k, n * p)
    k_hi, k_lo = int((flat > 3.5).sum()), int((flat < -3.5).sum())      # one-sided tails symmetric
    assert abs(k_hi - k_lo) < 4.5 * math.sqrt(k_hi + k_lo)


@pytest.mark.slow
def test_normals_moments_ks_and_tails(many):
    """Exactly standard normal at every exceedance level: each level's columns alone, every column
    alone, and the radius |z|^2 of the four columns (chi-square, 4 degrees of freedom)."""
    z = many[..., :4]
    flat = z.ravel()
    assert flat.size >= 12_000_000
    _check_standard_normal(flat)
    for j, level in enumerate(LEVELS):
        _check_standard_normal(z[:, j::len(LEVELS)].ravel())
        r2 = (z[:, j::len(LEVELS)] ** 2).sum(-1).ravel()
        assert stats.kstest(r2[:1_000_000], stats.chi2(4).cdf).pvalue > 1e-3, level
        far = stats.chi2.isf(1e-3, 4)
        k, n, p = int((r2 > far).sum()), r2.size, 1e-3
        assert abs(k - n * p) < 4.5 * math.sqrt(n * p), (level, k, n * p)
    assert stats.kstest(z[..., 3].ravel()[:1_000_000], "norm").pvalue > 1e-3
    assert np.abs(flat).max() < 15.0                   # the transforms' bound with 52-bit uniforms


@pytest.mark.slow
def test_exceedances_are_a_bernoulli_process_at_the_level_rate():
    """A voxel's exceedance trials: the rate p_j of its level, geometric gaps, the same trials
    whatever window is asked for, and other trials for other voxels."""
    slots = D.NormalSlots(np.array([NORMAL, NORMAL, NORMAL]), keys(3))
    vkey = H.voxel_keys(np.arange(2000, dtype=np.uint64), 5)
    for level in (2, 6, 10):
        p = slots.ladder.p[level]
        assert p == pytest.approx(2.0 ** -level, rel=1e-9)
        assert stats.gamma(slots.m).sf(slots.ladder.s[level]) == pytest.approx(p, rel=1e-9)
        ptr, exc = D.exceedances(vkey, np.full(2000, level), 20000, slots)
        n = 2000 * 20000
        assert abs(len(exc) - n * p) < 4.5 * math.sqrt(n * p * (1 - p))
        # gaps before each voxel's first exceedances: geometric, P(gap > g) = (1 - p)^g
        gaps = np.concatenate([np.diff(np.concatenate([[-1], exc[ptr[i]:ptr[i + 1]]]))[:3] for i in range(2000)])
        for g in (int(0.5 / p), int(1 / p), int(2 / p)):
            q = (1 - p) ** g
            k = int((gaps > g).sum())
            assert abs(k - len(gaps) * q) < 4.5 * math.sqrt(len(gaps) * q * (1 - q)), (level, g)
        ptr_np, exc_np = D.exceedances(vkey[:50], np.full(50, level), 20000, slots, kernel="numpy")
        assert np.array_equal(exc_np, exc[:ptr[50]]) and np.array_equal(ptr_np, ptr[:51])
    short = D.exceedances(vkey, np.full(2000, 6), 7000, slots)
    long_ = D.exceedances(vkey, np.full(2000, 6), 20000, slots)
    for i in (0, 7, 1999):
        a = short[1][short[0][i]:short[0][i + 1]]
        b = long_[1][long_[0][i]:long_[0][i + 1]]
        assert np.array_equal(a, b[b < 7000])
    assert not np.array_equal(long_[1][long_[0][0]:long_[0][1]], long_[1][long_[0][1]:long_[0][2]])


@pytest.mark.slow
def test_pairs_above_and_below_their_level_have_the_conditional_laws():
    """Per kind: an exceedance's S = sum of its slots' exponentials is Gamma(m) conditioned above
    the level's threshold (drawn from the tail without rejection), a pair below it Gamma(m)
    conditioned below (drawn by rejection), and the split of S into the slots is uniform."""
    for n_normal in (1, 3, 4, 7):
        slots = D.NormalSlots(np.full(n_normal, NORMAL), keys(n_normal, 4))
        m = slots.m
        base = H._mix_np(np.arange(400_000, dtype=np.uint64) * np.uint64(31) + np.uint64(9))
        for level in (2, 8, 30):
            s0 = slots.ladder.s[level]
            lev = np.full(len(base), level)
            S1, E1 = D.slot_sums_np(base, np.ones(len(base), np.int64), lev, slots)
            S2, E2 = D.slot_sums_np(base, np.full(len(base), 2), lev, slots)
            assert (S1 > s0).all() and (S2 <= s0).all()
            g = stats.gamma(m)
            tail = lambda x, g=g, s0=s0: 1.0 - g.sf(x) / g.sf(s0)            # noqa: E731
            below = lambda x, g=g, s0=s0: g.cdf(x) / g.cdf(s0)               # noqa: E731
            assert stats.kstest(S1[:200_000], tail).pvalue > 1e-3, (n_normal, level)
            assert stats.kstest(S2[:200_000], below).pvalue > 1e-3, (n_normal, level)
            if m > 1:           # the first slot's share of S: Beta(1, m - 1), independent of S
                share = E1[0] / S1
                assert stats.kstest(share[:200_000], stats.beta(1, m - 1).cdf).pvalue > 1e-3
                assert abs(np.corrcoef(share, S1)[0, 1]) < 5 / math.sqrt(len(S1))
            # the numba kernel draws the same numbers
            E = np.zeros((max(m, 1), 1))
            for i in range(0, len(base), 40_000):
                for kind, S in ((1, S1), (2, S2)):
                    assert D.slot_sum(base[i], kind, s0, slots.ladder.cumw[level], m, slots.ky, slots.kg, slots.kmix,
                                      E, 0) == S[i]


@pytest.mark.slow
def test_uniform_sign_and_sphere(many):
    u = many[..., 4].ravel()
    n = u.size
    assert -1 < u.min() and u.max() < 1
    assert abs(u.mean()) < 5 * math.sqrt(1 / 3 / n) and abs(u.var() - 1 / 3) < 5 * math.sqrt(4 / 45 / n)
    assert stats.kstest(u[:1_000_000], stats.uniform(-1, 2).cdf).pvalue > 1e-3
    s = many[..., 5].ravel()
    assert set(np.unique(s)) == {-1.0, 1.0}
    assert abs((s > 0).sum() - n / 2) < 5 * math.sqrt(n / 4)
    v = many[..., 6:9].reshape(-1, 3)
    assert np.abs(np.linalg.norm(v, axis=1) - 1).max() < 1e-15
    assert np.abs(v.mean(0)).max() < 5 / math.sqrt(3 * n)
    assert np.abs(np.cov(v[:2_000_000].T) - np.eye(3) / 3).max() < 2e-3
    for a in range(3):   # Archimedes: each coordinate of a uniform unit vector is uniform on [-1, 1]
        assert stats.kstest(v[:1_000_000, a], stats.uniform(-1, 2).cdf).pvalue > 1e-3


@pytest.mark.slow
def test_draws_are_independent_between_columns_voxels_and_trials(many):
    z = many[..., 0]                                   # (trials, voxels)
    lim = 5 / math.sqrt(z.size)

    def corr(a, b):
        return np.corrcoef(a.ravel(), b.ravel())[0, 1]
    for c in range(1, 9):                              # columns, also through their squares
        assert abs(corr(z, many[..., c])) < lim, c
        other = many[..., c] if c == 5 else many[..., c] ** 2      # column 5: signs, s^2 = 1
        assert abs(corr(z ** 2, other)) < lim, c
    assert abs(corr(z[:, 1:], z[:, :-1])) < lim        # neighbouring voxels
    assert abs(corr(z[1:], z[:-1])) < lim              # consecutive trials
    assert abs(corr(z[1:] ** 2, z[:-1] ** 2)) < lim
    # a voxel's draws do not depend on which other voxels or trials are drawn with it
    fam = np.array([NORMAL, SPHERE, SPHERE, SPHERE])
    vids = np.arange(50, dtype=np.uint64)
    a = K.point_draws(vids, np.arange(300), fam, keys(4), 7)
    b = K.point_draws(vids[::-1], np.arange(100, 300), fam, keys(4), 7)
    assert np.array_equal(a[100:], b[:, ::-1])
