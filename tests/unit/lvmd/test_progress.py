"""Progress that tells the truth (issue 16 §6): the time left from each item's work, checked on a
simulated run (no wall clock) where items cost a + b·size with noise, dense items first as in
seed 001's Table A.1 order."""

from __future__ import annotations

import numpy as np

from lvmd.design.run import work_size
from lvmd.design.seed001 import seed001_preset
from lvmd.progress import WorkEstimate


def _simulate(sizes: list[float], cost, workers: int):
    """List scheduling of the items in order on `workers`; yields (finish time, item, duration)."""
    free = [0.0] * workers
    events = []
    for k, s in enumerate(sizes):
        w = int(np.argmin(free))
        dur = cost(s)
        free[w] += dur
        events.append((free[w], k, dur))
    return sorted(events), max(free)


def test_estimates_stay_within_1_5_of_the_truth_after_the_first_tenth():
    study = seed001_preset()
    sizes = [work_size(study, s) for _, s, _ in study.configurations()]
    assert sizes[0] > 5 * sizes[-1]            # the dense configurations come first
    rng = np.random.default_rng(1)
    for workers in (1, 2):
        events, total = _simulate(sizes, lambda s: (0.3 + 2e-6 * s) * rng.uniform(0.85, 1.15), workers)
        est = WorkEstimate(dict(enumerate(sizes)), workers)
        naive = []
        for n, (t, k, dur) in enumerate(events, start=1):
            est.done(k, dur, t)
            truth = total - t
            if t < 0.1 * total or truth < 1.0:
                continue
            ratio = est.seconds_left(t) / truth
            assert 1 / 1.5 <= ratio <= 1.5, (workers, n, ratio)
            naive.append(t / n * (len(sizes) - n) / truth)
        # the per-configuration average (what lvmd design printed before) is off by more
        assert max(naive) > 1.5


def test_proportional_until_two_sizes_are_known():
    est = WorkEstimate({1: 100.0, 2: 100.0, 3: 10.0}, workers=1)
    est.done(1, 5.0, 5.0)
    assert est.model() == (0.0, 0.05)
    assert est.seconds_left(5.0) == 5.0 + 0.5
    est.done(2, 5.0, 10.0)
    est.done(3, 1.4, 11.4)
    a, b = est.model()
    assert abs(a + 100 * b - 5.0) < 1e-9 and abs(a + 10 * b - 1.4) < 1e-9
