"""End to end: `lvmd sim --scenario tilt` (a socketcand server) and `lvmd run` as separate
processes; tilt observations of both CAN devices arrive on zenoh and fusion says once that it does
not fuse them yet (said every 5 s per sensor)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from lvmd.bus import Bus, client_settings
from lvmd.procs import stop_group
from tests.support.procs import free_port, start_lvmd

pytestmark = pytest.mark.e2e


def test_tilt_end_to_end(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    site = tmp_path / "site.toml"
    start = lambda args: start_lvmd(*args)  # noqa: E731
    sim = start(["sim", "--scenario", "tilt", "--site-out", str(site), "--dir", str(tmp_path), "--zenoh", endpoint])
    try:
        t_end = time.time() + 20
        while not site.exists():
            assert sim.poll() is None and time.time() < t_end
            time.sleep(0.05)
        bus = Bus("tilt", client_settings(endpoint))     # subscribed before the daemon starts
        obs, diag = [], []
        lock = threading.Lock()
        subs = [bus.subscribe(bus.keys.obs("*"), lambda k, p: (lock.acquire(), obs.append(json.loads(p)), lock.release())),
                bus.subscribe(bus.keys.diag("**"), lambda k, p: diag.append(json.loads(p)))]
        run = start(["run", "--site", str(site), "--obs-wire", "both"])  # this test reads lvm.obs/1 JSON
        # the reminder repeats every 5 s: wait for both (at most 20 s on a loaded machine)
        t_end = time.time() + 20.0
        while time.time() < t_end and {d.get("sensor") for d in diag if d.get("event") == "not_fused"} != {"imu-1", "incl-1"}:
            time.sleep(0.5)
        time.sleep(1.0)
        for s in subs:
            s.undeclare()
        bus.close()
        stop_group(run, 10)
    finally:
        stop_group(sim, 10)
    by = {s: [o for o in obs if o["sensor"] == s] for s in ("incl-1", "imu-1")}
    assert all(len(v) > 150 for v in by.values()), {k: len(v) for k, v in by.items()}
    for v in by.values():
        assert all(o["kind"] == "tilt" and np.all(np.isfinite(o["cov"])) for o in v)
        assert max(abs(o["roll"]) for o in v) < 0.06   # the simulated probe tilts by ≤ 0.05 rad
    not_fused = [d for d in diag if d.get("event") == "not_fused"]
    assert {d["sensor"] for d in not_fused} == {"imu-1", "incl-1"}   # repeated every 5 s with a count
