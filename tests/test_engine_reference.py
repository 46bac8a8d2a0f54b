"""The engine against a plain, obviously right, slow reference; determinism; certification."""


import numba
import numpy as np
import pytest
from scipy import ndimage
from scipy.stats import beta

from margins.engine import streams
from margins.case.settings import Settings
from margins.engine.growth import grow
from margins.engine.montecarlo import MonteCarloScorer, certify
from margins.engine.kernel import point_draws
from margins.core.binomial import lower_bound, trials_to_certify
from margins.engine.preservation import FailSet, ShellUnion
from margins.engine.trial import TrialModel

from . import synth


def reference_margin(mask, grid, model, p_target, st: Settings, crop):
    """Method.md section 2 written out plainly: every iteration re-simulates the whole shell.

    Same random numbers as the engine (shared draws per stream, per-point draws by voxel id), its
    own displacement (the sources' exact model), its own SDF and interpolation (scipy)."""
    S = mask[crop.slices]
    cg = crop.grid
    sdf = synth.test_sdf(S, cg.spacing)
    st_el = ndimage.generate_binary_structure(3, {6: 1, 18: 2, 26: 3}[st.connectivity])
    streams_ = {name: model.stream(name, st.trials) for name in ("rank", "stop")}

    def failures(vox, stream):
        """(P, T) damage for the voxels `vox` (crop indices)."""
        pts = cg.index_to_physical(vox)
        vids = grid.linear_ids(vox + crop.lo)
        theta_cols = 0
        e = np.zeros((stream.n_trials, len(vox), 3))
        col = 0
        for src in model.sources:
            th = stream.theta[:, theta_cols:theta_cols + src.shared_dim]
            theta_cols += src.shared_dim
            xis = []
            for term in src.point_terms(pts):
                d = term.L.shape[2]
                xis.append(point_draws(vids, np.arange(stream.n_trials), model.fam[col:col + d],
                                       model.colkey[col:col + d], stream.key))
                col += d
            e += src.exact_displacement(pts, th, xis)
        q = vox[None, :, :] + e @ np.linalg.inv(cg.index_to_physical_matrix).T
        val = ndimage.map_coordinates(sdf, q.reshape(-1, 3).T, order=1, mode="nearest")
        return (val.reshape(stream.n_trials, len(vox)) < stream.thresh[:, None]).T

    occupied = S.copy()
    it = 0
    while True:
        shell = np.argwhere(ndimage.binary_dilation(occupied, structure=st_el) & ~occupied)
        fA = failures(shell, streams_["rank"])
        fB = failures(shell, streams_["stop"])
        pres = 1.0 - fB.any(axis=0).mean()
        if pres >= p_target or it >= st.max_iterations:
            return occupied & ~S, it, pres, 1.0 - fA.any(axis=0).mean()
        risk = fA.sum(axis=1)
        flat = np.ravel_multi_index(shell.T, S.shape)
        order = np.lexsort((flat, sdf[tuple(shell.T)], -risk))
        k = max(1, int(np.ceil(st.add_fraction * len(shell))))
        occupied[tuple(shell[order[:k]].T)] = True
        it += 1


@pytest.fixture(scope="module")
def mixed_case():
    grid = synth.cube_grid((26, 24, 28), (0.3, 0.3, 0.4))
    mask = synth.sphere(grid, 1.5, centre=(0.1, -0.2, 0.0))
    sources = [synth.gaussian([0.15, 0.1, 0.25], "shared", grid), synth.gaussian(0.06, "per_point", grid),
               synth.uniform([0.03, 0.0, 0.05], "per_point", grid)]
    return grid, mask, synth.model(sources, seed=11)


@pytest.mark.parametrize("prefix", [None, 40])
def test_engine_equals_full_resimulation(mixed_case, monkeypatch, prefix):
    """Identical to the reference; also when stream B starts on a 40-trial prefix (the upper
    bound from a prefix only ever rules out stopping, so no decision changes) - and then B
    costs fewer evaluations."""
    grid, mask, model = mixed_case
    st = Settings(trials=600, seed=11, add_fraction=0.1, certify=False, max_iterations=60)
    if prefix:
        monkeypatch.setattr(MonteCarloScorer, "FIRST_PREFIX", prefix)
    res = grow("m", mask, grid, model, [0.95], st)
    ref_margin, ref_it, ref_stop, ref_rank = reference_margin(mask, grid, model, 0.95, st, res.crop)
    assert res.iterations == ref_it > 3
    assert np.array_equal(res.margin, ref_margin)
    assert res.in_sample_stop == ref_stop
    assert res.in_sample_rank == ref_rank
    trials_b = [h["stop_trials"] for h in res.history]
    assert trials_b == sorted(trials_b) and trials_b[-1] == 600
    entered = res.history[-1]["margin_voxels"] + res.history[-1]["shell_voxels"]
    full = 2 * 600 * entered + len(res.shell) * st.validation_count(0.95)   # A, B, final check
    if prefix:
        assert trials_b[0] == prefix and res.evaluations < full - 0.1 * 600 * entered
    else:
        assert res.evaluations == full
    # stopped by the iteration cap far from the target: B is completed for the report, and the
    # last history entry shows the exact figure
    capped = grow("m", mask, grid, model, [0.95], st.model_copy(update={"max_iterations": 2}))
    assert capped.stop_reason == "max_iterations" and capped.history[-1]["stop_trials"] == 600
    assert capped.history[-1]["preservation_stop"] == capped.in_sample_stop < 0.95
    if prefix:
        assert capped.history[0]["stop_trials"] == prefix


def test_same_seed_same_voxels_any_thread_count(mixed_case):
    grid, mask, model = mixed_case
    st = Settings(trials=800, seed=11, add_fraction=0.1)
    a = grow("m", mask, grid, model, [0.95], st)
    old = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        b = grow("m", mask, grid, model, [0.95], st)
    finally:
        numba.set_num_threads(old)
    assert np.array_equal(a.margin, b.margin)
    assert a.validation == b.validation and a.history == b.history
    other = synth.model(model.sources, seed=12)
    c = grow("m", mask, grid, other, [0.95], Settings(trials=800, seed=12, add_fraction=0.1))
    assert not np.array_equal(a.margin, c.margin)   # the seed matters


def test_streams_are_independent_and_reproducible():
    k = {streams.stream_key(0, "rank"), streams.stream_key(0, "stop"), streams.stream_key(0, "certify", 1),
         streams.stream_key(0, "certify", 2), streams.stream_key(1, "rank")}
    assert len(k) == 5
    vids = np.arange(50, dtype=np.uint64)
    fam = np.array([0, 0, 0, 1, 2])
    keys = np.array([streams.column_key(0, 0, c) for c in range(5)], dtype=np.uint64)
    a = point_draws(vids, np.arange(4000), fam, keys, streams.stream_key(0, "rank"))
    b = point_draws(vids[::-1], np.arange(4000), fam, keys, streams.stream_key(0, "rank"))
    assert np.array_equal(a, b[:, ::-1])            # a voxel's draws do not depend on order
    z = a[..., :3].ravel()
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01
    u = a[..., 3].ravel()
    assert abs(u.mean()) < 0.01 and abs(u.var() - 1 / 3) < 0.01 and u.min() >= -1 and u.max() <= 1
    assert set(np.unique(a[..., 4])) == {-1.0, 1.0}
    # different voxels / columns are uncorrelated
    assert abs(np.corrcoef(a[:, 0, 0], a[:, 1, 0])[0, 1]) < 0.05
    assert abs(np.corrcoef(a[:, 0, 0], a[:, 0, 1])[0, 1]) < 0.05


def test_an_undergrown_margin_is_not_certified(mixed_case):
    grid, mask, model = mixed_case
    res = grow("m", mask, grid, model, [0.99], Settings(trials=800, seed=11, max_iterations=2))
    assert not res.converged and res.stop_reason == "max_iterations"
    assert res.validation is not None and not res.validation.certified and not res.certified
    full = grow("m", mask, grid, model, [0.99], Settings(trials=800, seed=11))
    assert full.certified and full.validation.lower_bound >= 0.99
    # the certification stream is not the stopping stream: re-certify the final shell on round 1
    tm = TrialModel(model, full.crop, full.sdf, grid)
    again = certify(tm, full.shell, full.validation.trials, full.validation.round, 0.99, 0.95)
    assert again == full.validation
    other = certify(tm, full.shell, full.validation.trials, full.validation.round + 7, 0.99, 0.95)
    assert other.preserved != full.validation.preserved


def test_clopper_pearson_bounds_match_scipy_beta():
    for x, n in [(99915, 100000), (950, 1000), (5, 5), (0, 10), (17, 20)]:
        lb = lower_bound(x, n, 0.95)
        ref = 0.0 if x == 0 else beta.ppf(0.05, x, n - x + 1)
        assert lb == pytest.approx(ref, rel=1e-12, abs=1e-15)
    assert lower_bound(100, 100) == pytest.approx(0.05 ** (1 / 100))
    n = trials_to_certify(0.999)
    assert lower_bound(n, n) >= 0.999 > lower_bound(n - 1, n - 1)


def test_fail_sets_and_union_are_exact():
    rng = np.random.default_rng(0)
    rows = rng.random((30, 1000)) < rng.random((30, 1)) * np.where(np.arange(30) % 2, 1.0, 0.03)[:, None]
    assert {bool(c * 32 > 1000) for c in rows.sum(1)} == {True, False}    # sparse and dense rows
    sets = [FailSet.from_row(r) for r in rows]
    for fs, r in zip(sets, rows):           # each set, alone in a union, is its row exactly
        one = ShellUnion(1000)
        one.add(fs)
        assert np.array_equal(one.counts, r) and fs.count == r.sum()
    u = ShellUnion(1000)
    for fs in sets:
        u.add(fs)
    assert np.array_equal(u.counts, rows.sum(0))
    for fs in sets[:10]:
        u.remove(fs)
    assert np.array_equal(u.counts, rows[10:].sum(0)) and u.failures == rows[10:].any(axis=0).sum()
    # a window of trials [500, 1000): the union lands on the whole stream's trials
    late = [FailSet.from_row(r, offset=500) for r in rows[:, 500:]]
    w = ShellUnion(1000)
    for fs in late:
        w.add(fs)
    assert np.array_equal(w.counts[:500], np.zeros(500)) and np.array_equal(w.counts[500:], rows[:, 500:].sum(0))
    assert w.failures_before(500) == 0 and w.failures_before(1000) == rows[:, 500:].any(0).sum()
