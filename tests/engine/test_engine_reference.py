"""The engine against a plain, obviously right, slow reference; determinism; certification."""


import itertools

import numba
import numpy as np
import pytest
from scipy import ndimage
from scipy.stats import beta

from margins.case.settings import Settings
from margins.core.binomial import lower_bound, trials_to_certify
from margins.engine import streams
from margins.engine.growth import grow
from margins.engine.kernel import point_draws
from margins.engine.montecarlo import MonteCarloScorer, certify, round_confidence
from margins.engine.preservation import FailStore
from margins.engine.trial import TrialModel
from tests import synth


def reference_margin(mask, grid, model, level, st: Settings, crop, reach):
    """docs/method.md section 2 written out plainly: every iteration re-simulates the whole
    drillable band (every voxel outside S u M within the reach, and every shell voxel so far).

    Same random numbers as the engine (shared draws per stream, per-point draws by voxel id and
    the voxel's exceedance level on the stream), its own displacement (the sources' exact model),
    its own cell distance and cell lookup."""
    S = mask[crop.slices]
    cg = crop.grid
    sdf = synth.cell_sdf(S, cg.spacing)
    st_el = ndimage.generate_binary_structure(3, {6: 1, 18: 2, 26: 3}[st.connectivity])
    streams_ = {name: model.stream(name, st.trials) for name in ("rank", "stop")}

    levels = TrialModel(model, crop, S, grid)       # only the draws' arrangement: each voxel's level

    def failures(vox, stream):
        """(P, T) damage for the voxels `vox` (crop indices)."""
        pts = cg.index_to_physical(vox)
        vids = grid.linear_ids(vox + crop.lo)
        theta_cols = 0
        e = np.zeros((stream.n_trials, len(vox), 3))
        xi = point_draws(vids, np.arange(stream.n_trials), model.fam, model.colkey, stream.key,
                         levels=levels.levels(vox, stream))
        col = 0
        for src in model.sources:
            th = stream.theta[:, theta_cols:theta_cols + src.shared_dim]
            theta_cols += src.shared_dim
            xis = []
            for term in src.point_terms(pts):
                d = term.L.shape[2]
                xis.append(xi[:, :, col:col + d])
                col += d
            e += src.exact_displacement(pts, th, xis)
        q = vox[None, :, :] + e @ np.linalg.inv(cg.index_to_physical_matrix).T
        return synth.in_cells(S, q).T

    occupied = S.copy()
    ever = np.zeros_like(S)
    it = 0
    while True:
        shell_mask = ndimage.binary_dilation(occupied, structure=st_el) & ~occupied
        ever |= shell_mask
        shell = np.argwhere(shell_mask)
        band = np.argwhere(((~S & (sdf < reach)) | ever) & ~occupied)
        pres = 1.0 - failures(band, streams_["stop"]).any(axis=0).mean()
        if pres >= level or it >= st.max_iterations:
            return occupied & ~S, it, pres, 1.0 - failures(shell, streams_["rank"]).any(axis=0).mean()
        risk = failures(shell, streams_["rank"]).sum(axis=1)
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


@pytest.mark.slow
@pytest.mark.parametrize("prefix", [None, 40])
def test_engine_equals_full_resimulation(mixed_case, monkeypatch, prefix):
    """The plain algorithm (A on all its trials, one step per iteration) is identical to the
    reference; also when stream B starts on a 40-trial prefix (the upper bound from a prefix only
    ever rules out stopping, so no decision changes), and without culling (which changes no
    boolean)."""
    grid, mask, model = mixed_case
    # the plain algorithm: every shell voxel ranked on all of A's trials, one step per iteration
    st = Settings(trials=600, seed=11, add_fraction=0.1, certify=False, max_iterations=60,
                  adaptive_ranking=False, layered_growth=False)
    if prefix:
        monkeypatch.setattr(MonteCarloScorer, "FIRST_PREFIX", prefix)
    res = grow("m", mask, grid, model, [0.95], st)
    ref_margin, ref_it, ref_stop, ref_rank = reference_margin(mask, grid, model, 0.95, st, res.crop, res.reach_mm)
    assert res.iterations == ref_it > 3
    assert np.array_equal(res.margin, ref_margin)
    assert res.in_sample_stop == ref_stop
    assert res.in_sample_rank == ref_rank
    trials_b = [h["stop_trials"] for h in res.history]
    assert trials_b == sorted(trials_b) and trials_b[-1] == 600
    if prefix:
        assert trials_b[0] == prefix
    assert res.culled > 0 and res.evaluations > 0
    monkeypatch.setattr(TrialModel, "__init__", _unculled(TrialModel.__init__))
    plain = grow("m", mask, grid, model, [0.95], st)
    assert plain.culled == 0 and plain.evaluations > res.evaluations
    assert np.array_equal(plain.margin, res.margin) and plain.history == res.history
    assert plain.validation == res.validation
    # stopped by the iteration cap far from the target: B is completed for the report, and the
    # last history entry shows the exact figure
    capped = grow("m", mask, grid, model, [0.95], st.model_copy(update={"max_iterations": 2}))
    assert capped.stop_reason == "max_iterations" and capped.history[-1]["stop_trials"] == 600
    assert capped.history[-1]["preservation_stop"] == capped.in_sample_stop < 0.95
    if prefix:
        assert capped.history[0]["stop_trials"] == prefix


def _unculled(init):
    def wrapped(self, *args, **kwargs):
        init(self, *args, **{**kwargs, "cull": False})
    return wrapped


@pytest.mark.slow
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


@pytest.mark.slow
def test_an_undergrown_margin_is_not_certified(mixed_case):
    grid, mask, model = mixed_case
    res = grow("m", mask, grid, model, [0.99], Settings(trials=800, seed=11, max_iterations=2))
    assert not res.converged and res.stop_reason == "max_iterations"
    assert res.validation is not None and not res.validation.certified and not res.certified
    full = grow("m", mask, grid, model, [0.99], Settings(trials=800, seed=11))
    assert full.certified and full.validation.lower_bound >= 0.99
    v = full.validation
    assert v.confidence == round_confidence(0.95, v.round) == 1 - 0.05 / 2 ** v.round
    # the certification stream is not the stopping stream: re-certify the final band
    tm = TrialModel(model, full.crop, full.structure, grid)
    occ = full.structure | full.margin
    band = np.argwhere(~occ & (tm.sd < full.reach_mm) | _shell_ever(full))
    again = certify(tm, band, v.trials, v.round, v.round, 0.99, 0.95)[0]
    assert again == v
    other = certify(tm, band, v.trials, v.round + 7, v.round, 0.99, 0.95)[0]
    assert other.preserved != v.preserved


def _shell_ever(res):
    """Voxels that were ever in the shell: the margin's first shell and the final shell."""
    out = np.zeros(res.structure.shape, bool)
    out[tuple(res.shell.T)] = True
    return out & ~(res.structure | res.margin)


def test_round_confidence_keeps_the_plan_at_its_level():
    """Round r at 1 - alpha / 2^r: the rounds' error rates add up to less than alpha."""
    rates = [1 - round_confidence(0.95, r) for r in range(1, 40)]
    assert rates[0] == pytest.approx(0.025) and rates[1] == pytest.approx(0.0125)
    assert sum(rates) < 0.05 and all(a > b for a, b in itertools.pairwise(rates))


def test_clopper_pearson_bounds_match_scipy_beta():
    for x, n in [(99915, 100000), (950, 1000), (5, 5), (0, 10), (17, 20)]:
        lb = lower_bound(x, n, 0.95)
        ref = 0.0 if x == 0 else beta.ppf(0.05, x, n - x + 1)
        assert lb == pytest.approx(ref, rel=1e-12, abs=1e-15)
    assert lower_bound(100, 100) == pytest.approx(0.05 ** (1 / 100))
    n = trials_to_certify(0.999)
    assert lower_bound(n, n) >= 0.999 > lower_bound(n - 1, n - 1)


def test_fail_store_and_union_are_exact():
    rng = np.random.default_rng(0)
    rows = rng.random((30, 1000)) < rng.random((30, 1)) * np.where(np.arange(30) % 2, 1.0, 0.03)[:, None]
    store = FailStore(100, 1000, 2)
    flat = np.arange(30) * 3
    for w, (a, b) in enumerate([(0, 400), (400, 1000)]):
        part = rows[:, a:b]
        ptr = np.concatenate([[0], np.cumsum(part.sum(1))])
        trials = np.concatenate([np.flatnonzero(r) + a for r in part]).astype(np.int32)
        store.add(flat, w, ptr, trials)
    assert np.array_equal(store.counts, rows.sum(0))
    assert store.failures_before(400) == rows[:, :400].any(0).sum()
    store.drop(flat[:10])
    assert np.array_equal(store.counts, rows[10:].sum(0)) and store.failures == rows[10:].any(axis=0).sum()
    assert set(store.kept_flat()) == set(flat[10:]) and not store.kept(flat[:10]).any()
    store._compact()                                  # compaction keeps every kept voxel's trials
    assert np.array_equal(np.sort(store.trials_of(store.slot[flat[10:]])),
                          np.sort(np.concatenate([np.flatnonzero(r) for r in rows[10:]])))
    store.drop(flat[10:])
    assert store.failures == 0 and store.estimate == 1.0
