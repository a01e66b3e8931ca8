"""End to end: `lvmd sim --scenario rlat` (socketcand) and `lvmd run` as separate processes:
four transmitters' angles fused into A, B and the V-bar tip V, checked against the truth key, and
the angles' times are the receiver's clock mapped to the site (not the host's arrival times)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from lvmd.bus import Bus, client_settings
from lvmd.obsfeed import ObservationFeed
from lvmd.procs import stop_group
from tests.support.procs import free_port, start_lvmd

pytestmark = pytest.mark.e2e


def test_rlat_end_to_end(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    site = tmp_path / "site.toml"
    start = lambda args: start_lvmd(*args)  # noqa: E731
    sim = start(["sim", "--scenario", "rlat", "--site-out", str(site), "--dir", str(tmp_path), "--zenoh", endpoint])
    try:
        t_end = time.time() + 20
        while not site.exists():
            assert sim.poll() is None and time.time() < t_end
            time.sleep(0.05)
        bus = Bus("rlat", client_settings(endpoint))
        pts, truth = [], {}
        lock = threading.Lock()

        def on_point(k, p):
            with lock:
                pts.append(json.loads(p))

        def on_truth(k, p):
            d = json.loads(p)
            truth[d["target"]] = np.array(d["x"])
        flags: list[tuple[float, bool]] = []  # (arrival, clock_unsynced) of each observation

        def on_obs(observations):
            now = time.monotonic()
            with lock:
                flags.extend((now, "clock_unsynced" in o.flags) for o in observations)
        subs = [bus.subscribe(bus.keys.point("*"), on_point), bus.subscribe(bus.keys.truth("*"), on_truth),
                ObservationFeed(bus, on_obs)]
        run = start(["run", "--site", str(site)])
        t_run = time.monotonic()
        time.sleep(8.0)
        for s in subs:
            s.undeclare()
        bus.close()
        out = (stop_group(run, 10), run.stdout.read())[1]
    finally:
        stop_group(sim, 10)
    tips = [p for p in pts if p["target"] == "V" and p["x"] is not None and p["verdict"] == "accepted"]
    assert len(tips) > 50, out[-2000:]
    d2 = [(np.array(p["x"]) - truth["V"]) @ np.linalg.solve(np.array(p["cov"]), np.array(p["x"]) - truth["V"])
          for p in tips]
    print(f"rlat: {len(tips)} accepted tips, mean (x−x_true)ᵀΣ⁻¹(x−x_true) = {np.mean(d2):.2f}")
    assert np.mean(d2) < 4.5 and min(len(p["sensors"]) for p in tips) >= 3   # 3–4 transmitters per 21 ms epoch
    # the clock model fits its first line after a 1 s block: from then on every angle has the
    # receiver's time (the simulator once sent its pulses out of order, and the model kept
    # restarting: every observation was `clock_unsynced`, with its host arrival time)
    later = [unsynced for t, unsynced in flags if t > t_run + 4.0]
    assert len(later) > 300 and not any(later), f"{sum(later)} of {len(later)} clock_unsynced"
