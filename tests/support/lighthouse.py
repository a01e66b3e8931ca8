"""What the Lighthouse end-to-end tests share."""

from __future__ import annotations

import time
from pathlib import Path


def serve_uncalibrated(scenario: str, site: Path, endpoint: str, *args: str):
    """`lvmd sim --scenario <scenario>` writing `site`, then the site as one made without the
    stations' factory calibration (the driver must decode their OOTX); returns (the simulator's
    process, the site document)."""
    import tomllib

    from lvmd.tables import dump_site_toml
    from tests.support.procs import start_lvmd

    sim = start_lvmd("sim", "--scenario", scenario, "--site-out", str(site), "--zenoh", endpoint, *args)
    t_end = time.time() + 20
    while not site.exists():
        assert sim.poll() is None and time.time() < t_end
        time.sleep(0.05)
    doc = tomllib.loads(site.read_text())
    for s in doc["sensor"]:
        s.get("lighthouse", {}).pop("cal", None)
    site.write_text(dump_site_toml(doc))
    return sim, doc


def wait_calibrated(obs: list, lock, stations: set[str], deadline: float) -> float | None:
    """Wait (until time.monotonic() ≥ deadline) for an observation of every station in `stations`
    without the `uncalibrated-station` flag in `obs` (a list of (arrival, Observation) that a
    subscriber fills under `lock`); the arrival of the last station's first one, None at the deadline."""
    first: dict[str, float] = {}
    k = 0
    while time.monotonic() < deadline:
        with lock:
            new = obs[k:]
            k = len(obs)
        for t, o in new:
            if o.sensor in stations and "uncalibrated-station" not in o.flags:
                first.setdefault(o.sensor, t)
        if stations <= first.keys():
            return max(first.values())
        time.sleep(0.1)
    return None


def wait_points(pts: list, lock, after: float, epochs: int, deadline: float) -> int:
    """Wait (until time.monotonic() ≥ deadline) for accepted points of `epochs` distinct epochs
    (their t_ns) arriving after `after` in `pts` (a list of (arrival, lvm.point/1) filled under
    `lock`); the number of epochs seen."""
    n = 0
    while time.monotonic() < deadline:
        with lock:
            n = len({p["t_ns"] for t, p in pts if t > after and p["x"] is not None and p["verdict"] == "accepted"})
        if n >= epochs:
            break
        time.sleep(0.2)
    return n


class SiteListener:
    """What a Lighthouse end-to-end test hears on a site's bus: points (arrival, lvm.point/1),
    the truth (target → x), observations (arrival, Observation) and diag samples, under `lock`."""

    def __init__(self, bus) -> None:
        import json
        import threading

        import numpy as np

        from lvmd.obsfeed import ObservationFeed

        self.bus, self.lock = bus, threading.Lock()
        self.pts: list = []
        self.truth: dict = {}
        self.obs: list = []
        self.diag: list = []

        def on_point(k, p):
            with self.lock:
                self.pts.append((time.monotonic(), json.loads(p)))

        def on_truth(k, p):
            d = json.loads(p)
            self.truth[d["target"]] = np.array(d["x"])

        def on_obs(observations):
            now = time.monotonic()
            with self.lock:
                self.obs.extend((now, o) for o in observations)

        self.subs = [bus.subscribe(bus.keys.point("*"), on_point), bus.subscribe(bus.keys.truth("*"), on_truth),
                     bus.subscribe(bus.keys.diag("**"), lambda k, p: self.diag.append(json.loads(p))),
                     ObservationFeed(bus, on_obs)]  # fmt: skip

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.bus.close()
