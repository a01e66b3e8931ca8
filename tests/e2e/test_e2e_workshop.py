"""End to end, the `workshop` scenario (issue 4 item 7): every family's simulators in one process,
`lvmd run` in another, a third peer checks that observations of every family arrive, that fused
points combine every family that measures positions, and that the config queryable names each
sensor's driver."""

from __future__ import annotations

import json
import threading
import time

import pytest

from lvmd.bus import Bus, client_settings
from lvmd.obsfeed import ObservationFeed
from lvmd.procs import stop_group
from tests.support.procs import free_port, start_lvmd

pytestmark = pytest.mark.e2e

FAMILY = {"us": "cricket", "lt": "laser tracker", "tx": "rotary laser", "cam": "IR camera", "incl": "inclinometer",
          "imu": "IMU"}


def test_workshop(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    site = tmp_path / "site.toml"
    start = lambda args: start_lvmd(*args)  # noqa: E731
    sim = start(["sim", "--scenario", "workshop", "--site-out", str(site), "--dir", str(tmp_path), "--zenoh", endpoint,
                 "--clean"])
    try:
        t_end = time.time() + 30
        while not site.exists():
            assert sim.poll() is None and time.time() < t_end, sim.stdout.read() if sim.poll() is not None else ""
            time.sleep(0.1)
        bus = Bus("workshop", client_settings(endpoint))
        obs_families, points = set(), []
        lock = threading.Lock()

        def on_obs(observations):  # lvm.obsbatch/1, the daemon's default (lvmd.obsfeed decodes it)
            with lock:
                obs_families.update(o.sensor.split("-")[0] for o in observations)

        subs = [ObservationFeed(bus, on_obs),
                bus.subscribe(bus.keys.point("*"), lambda k, p: points.append(json.loads(p)))]
        run = start(["run", "--site", str(site)])
        time.sleep(12.0)
        config = bus.get_json(bus.keys.config)
        for s in subs:
            s.undeclare()
        bus.close()
        out = (stop_group(run, 10), run.stdout.read())[1]
    finally:
        stop_group(sim, 10)
    assert obs_families >= set(FAMILY), (obs_families, out[-2000:])
    full = [p for p in points if p["target"] == "A" and p["x"] is not None
            and {s.split("-")[0] for s in p["sensors"]} >= {"us", "lt", "tx", "cam"}]
    assert full, out[-2000:]
    print(f"workshop: {len(points)} points; {len(full)} of A combine Cricket, trackers, rotary lasers and "
          f"cameras; largest n_obs {max(p['n_obs'] for p in full)}")
    drivers = {s["driver"] for s in config[0]["sensor"]}
    assert drivers >= {"cricket", "geocom", "emscon", "rlat-can", "wiimote", "pixart-serial", "cia410", "mm7"}
