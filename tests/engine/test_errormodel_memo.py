"""The kept stream draws (margins.engine.errormodel.DrawMemo): a model that shares its memo with
others, or asks for a stream again, gets the very streams a fresh model draws, bit for bit; a
different stream (name, round, trials, seed, source) is never served from another's draws."""

import pickle

import numpy as np

from errormodels.base import SourceContext
from errormodels.robot import Robot, RobotConfig
from errormodels.segmentation import Segmentation, SegmentationConfig
from margins.engine.errormodel import DrawMemo, ErrorModel
from margins.studies.sensitivity import ScaledSource
from tests.synth import cube_grid, gaussian, preset_source


def sources():
    """A robot with its mount term, a boundary shift, two shared Gaussians and a scaled one (the
    same inner source: the same random numbers, another source)."""
    robot = Robot(RobotConfig(**preset_source("robot")), SourceContext(grid=None))
    seg = Segmentation(SegmentationConfig(type="segmentation", sigma_mm=0.05, mean_mm=0.02), SourceContext(grid=None))
    g = cube_grid(5, 1.0)
    a, b = gaussian([0.2, 0.1, 0.3], "shared", g), gaussian(0.4, "shared", g)
    return [robot, seg, a, b, ScaledSource(a, 3.0)]


def same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("theta", "thresh", "mount")) and \
        (a.name, a.round, a.n_trials, a.key) == (b.name, b.round, b.n_trials, b.key)


REQUESTS = [("rank", 300, 0), ("stop", 300, 0), ("certify", 500, 1), ("certify", 500, 2), ("rank", 200, 0)]


def test_shared_memo_streams_equal_fresh_draws_for_every_variant():
    srcs = sources()
    memo = DrawMemo()
    variants = [([0, 1, 2, 3], 0), ([0], 0), ([1, 3], 0), ([2, 3], 0), ([3, 2], 0), ([0, 1, 2, 3], 5)]
    for keep, seed in variants + [([4, 3], 0)]:          # (kept sources, seed); 4 has 2's budget index
        ids = [2 if i == 4 else i for i in keep]
        shared = ErrorModel([srcs[i] for i in keep], seed, 0.25, source_ids=ids, draws=memo)
        for name, n, rnd in REQUESTS + REQUESTS:                # each stream asked twice
            fresh = ErrorModel([srcs[i] for i in keep], seed, 0.25, source_ids=ids, draws=DrawMemo(0))
            assert same(shared.stream(name, n, rnd), fresh.stream(name, n, rnd)), (keep, seed, name, n, rnd)
    assert memo.hits > 0
    # different streams are different draws (the memo's key tells them apart)
    m = ErrorModel(srcs, 0, draws=memo)
    a, b = m.stream("certify", 500, 1), m.stream("certify", 500, 2)
    assert not np.array_equal(a.theta, b.theta) and not np.array_equal(a.thresh, b.thresh)
    assert not np.array_equal(m.stream("rank", 300).theta, m.stream("stop", 300).theta)
    other = ErrorModel(sources(), 0, draws=memo)              # equal configuration, other objects
    assert same(other.stream("rank", 300), m.stream("rank", 300))


def test_callers_get_copies_and_the_cap_evicts():
    srcs = sources()
    memo = DrawMemo()
    m = ErrorModel(srcs, 1, draws=memo)
    s1 = m.stream("rank", 100)
    s1.theta[:] = 0.0
    s1.mount[:] = 0.0
    s1.thresh[:] = 0.0
    s2 = m.stream("rank", 100)
    fresh = ErrorModel(srcs, 1, draws=DrawMemo(0)).stream("rank", 100)
    assert same(s2, fresh) and np.abs(fresh.theta).max() > 0
    robot_bytes = 100 * (srcs[0].shared_dim + 36) * 8              # the robot's theta and compliances
    small = DrawMemo(cap_bytes=robot_bytes + 1)
    m = ErrorModel(srcs, 1, draws=small)
    for name in ("rank", "stop", "rank", "stop"):
        assert same(m.stream(name, 100), ErrorModel(srcs, 1, draws=DrawMemo(0)).stream(name, 100))
        assert small._bytes <= small.cap
    assert len(small._items) < 2 * 5 and small.hits < 2 * 5       # some were dropped and drawn again


def test_a_pickled_model_starts_with_an_empty_memo():
    m = ErrorModel(sources(), 2)
    before = m.stream("rank", 200)
    assert m.draws._items
    copy = pickle.loads(pickle.dumps(m))
    assert not copy.draws._items and copy.draws.cap == m.draws.cap
    assert same(copy.stream("rank", 200), before)
