"""Which observations the fusion loop calls late (fusion_loop.place, fusion.epochs.is_late): one
whose epoch was fused already, judged on the observations' own times. A loop draining a backlog
(every observation seconds old by the wall clock) still fuses every epoch: a wall-clock rule
dropped the first observation of each new epoch then, hence all of them (the 10-minute soak of
benchmarks/pipeline.py lost 476,010 observations that way)."""

from __future__ import annotations

import numpy as np

from lvmd.fusion_loop import FusionLoop
from lvmd.model import Observation
from lvmd.site import parse_site

T0 = 10**18
SITE = {"site": {"name": "lab", "epoch_window_s": 0.1},
        "sensor": [{"id": f"s{i}", "kind": "distance", "position": p, "sigma": {"d": 0.001}}
                   for i, p in enumerate([[0, 0, 3.0], [4, 0, 3.0], [0, 4, 3.0], [4, 4, 3.0], [2, 2, 3.5]])]}


class Bus:
    def __init__(self):
        self.said, self.points = [], []

    def diag(self, scope, event, **f):
        self.said.append((event, f))

    def put(self, key, payload, attachment=None):
        if "/point/" in key:
            self.points.append(payload)

    class keys:
        @staticmethod
        def point(t):
            return f"lvm/@v1/lab/point/{t}"


def _epoch(site, k: int, rng, dt_ns: int = 0) -> list[Observation]:
    X = np.array([1.0, 1.5, 0.5])
    return [Observation("lab", s.id, "A", T0 + k * 10**9 + i * 1000 + dt_ns, k, "distance",
                        {"d": float(np.linalg.norm(X - s.position)) + rng.normal(0, 0.001)}, np.array([[1e-6]]))
            for i, s in enumerate(site.sensors.values())]


def test_a_backlog_in_order_is_fused_not_dropped_as_late():
    site = parse_site(SITE, "lab.toml")
    bus = Bus()
    loop = FusionLoop(site, bus, now_ns=lambda: T0 + 100 * 10**9, warm_up=False)  # 100 s behind
    rng = np.random.default_rng(2)
    for k in range(10):
        for obs in _epoch(site, k, rng):
            loop._publish(loop.place(obs, "k"))
    loop._publish(loop.core.flush_epochs())
    loop._flush_points()
    assert loop.counters["late_observations"] == 0
    assert loop.counters["observations"] == 50 and len(bus.points) == 10


def test_an_observation_whose_epoch_was_fused_is_late_and_said():
    site = parse_site(SITE, "lab.toml")
    bus = Bus()
    loop = FusionLoop(site, bus, now_ns=lambda: T0, warm_up=False)
    rng = np.random.default_rng(3)
    for k in range(3):
        for obs in _epoch(site, k, rng):
            loop._publish(loop.place(obs, "k"))  # epoch k closes when epoch k + 1 starts (> 2 windows)
    straggler = _epoch(site, 0, rng, dt_ns=50_000_000)[0]  # inside epoch 0's window, 50 ms after its start
    assert loop.place(straggler, "k") == [] and loop.counters["late_observations"] == 1
    assert any(e == "late_observations" for e, _ in bus.said)
    # one from before the first epoch is late too; one after the newest closed window is not
    early = _epoch(site, -1, rng)[0]
    loop.place(early, "k")
    assert loop.counters["late_observations"] == 2
    fresh = _epoch(site, 3, rng)[0]
    loop.place(fresh, "k")
    assert loop.counters["late_observations"] == 2 and loop.counters["observations"] == 16
