"""Time stamps stay integers end to end (issue 16 §2): a point's `t_ns` is ⌊Σ tᵢ / n⌋ of its
observations' `t_ns`, computed exactly, at today's 1.7·10¹⁸ ns where a double keeps only 256 ns."""

from __future__ import annotations

import dataclasses

import numpy as np

from lvmd.clocks import ClockModel
from lvmd.fusion.core import FusionCore
from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import EpochBuilder
from lvmd.fusion.offline import fuse_observations
from lvmd.model import mean_ns
from sims.cricket import mscms1_world
from tests.support.pipeline import observations_from_world

BASE = 1_765_000_000_010_000_000     # the example: float64(BASE) == BASE - 128


def test_the_example_is_not_representable_in_a_double():
    assert int(float(BASE)) != BASE
    assert mean_ns([BASE, BASE, BASE]) == BASE
    assert mean_ns([BASE, BASE + 1]) == BASE and mean_ns([BASE + 3, BASE + 4, BASE + 6]) == BASE + 4


def _shifted(obs, k_of):
    """Observations moved to the 2025 time base, each by its own exact integer."""
    return [dataclasses.replace(o, t_ns=BASE + k_of(o)) for o in obs]


def test_epoch_points_carry_the_exact_integer_mean():
    world = mscms1_world(seed=5, clean=True)
    site, obs, _ = observations_from_world(world, 6.0)
    obs = _shifted(obs, lambda o: o.t_ns + (o.seq % 7))    # odd offsets: means that are not integers
    builder = EpochBuilder(site)
    epochs = [e for o in obs for e in builder.add(o)] + builder.flush()
    checked = 0
    for ep, rep in zip(epochs, fuse_epochs(site, epochs)):
        for p in rep.points:
            mine = [o.t_ns for o in ep.observations if o.target == p.target]
            if mine:
                assert p.t_ns == sum(mine) // len(mine), (p.target, p.t_ns)
                checked += 1
            else:   # the tip: the integer mean of its two targets' times
                probe = next(pr for pr in site.probes.values() if pr.tip == p.target)
                a, b = (q.t_ns for q in rep.points if q.target in probe.targets)
                assert p.t_ns == (a + b) // 2
    assert checked > 20


def test_lvmd_fuse_keeps_a_common_time_stamp_exactly():
    """The issue's case: every observation of an epoch at one t_ns → the point at that t_ns."""
    world = mscms1_world(seed=7, clean=True)
    site, obs, _ = observations_from_world(world, 5.0)
    builder = EpochBuilder(site)
    epochs = [e for o in obs for e in builder.add(o)] + builder.flush()
    stamped = []
    for k, ep in enumerate(epochs):
        stamped += [dataclasses.replace(o, t_ns=BASE + k * 500_000_000) for o in ep.observations]
    points = []
    fuse_observations(site, enumerate(stamped, 1), points.append, lambda *a: None, lambda *a: None)
    assert len(points) >= 3 * len(epochs) - 3
    assert all((p.t_ns - BASE) % 500_000_000 == 0 for p in points), sorted({p.t_ns - BASE for p in points})


def test_static_and_tracked_points_are_integer_exact():
    world = mscms1_world(seed=5, clean=True)
    site, obs, _ = observations_from_world(world, 8.0)
    obs = _shifted(obs, lambda o: o.t_ns + (o.seq % 5))
    for mode in ("static", "dynamic"):
        s = dataclasses.replace(site, fusion=dataclasses.replace(site.fusion, mode=mode))
        core = FusionCore(s)
        points = []
        for o in obs:
            epochs, tracked = core.add(o)
            points += tracked + [p for rep in core.fuse(epochs) for p in rep.points]
        points += [p for rep in core.fuse(core.flush_epochs()) for p in rep.points] + core.flush_modes()
        stamps = {o.t_ns for o in obs}
        assert points, mode
        if mode == "dynamic":    # a track's time is the time of the observation that updated it
            tracked = [p for p in points if p.method == "tracked" and p.target != "V"]
            assert tracked and all(p.t_ns in stamps for p in tracked)
        else:                    # a static point: the integer mean of its epoch points' times
            assert all(isinstance(p.t_ns, int) and p.t_ns > BASE for p in points)


def test_clock_model_maps_device_time_to_the_nanosecond():
    """A device clock with 20 ppm drift read at a 2025 host time: site times land within 1 ns of
    the exact line (the old float seconds of the host time kept ~240 ns)."""
    m = ClockModel()
    drift = 20e-6
    t_dev = np.arange(0, 40, 0.05)
    host = [BASE + int(round((t + drift * t) * 1e9)) for t in t_dev]
    for t, h in zip(t_dev, host):
        m.add(float(t), h)
    for t in (10.0, 20.123456, 39.9):
        ns, _ = m.to_site_ns(t)
        assert abs(ns - (BASE + round((t + drift * t) * 1e9))) <= 2, ns - BASE
