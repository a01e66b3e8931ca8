"""End to end, the `workshop` scenario (issue 4 item 7): every family's simulators in one process,
`lvmd run` in another, a third peer checks that observations of every family arrive, that fused
points combine every family that measures positions, and that the config queryable names each
sensor's driver; and the same with `obs_wire = "node"` (lvm.obsnode/1): every device's batches of a
flush in one sample, none on the per-device keys, no observation missing."""

from __future__ import annotations

import json
import threading
import time
import tomllib

import pytest

from lvmd import obsnode
from lvmd.bus import Bus, client_settings
from lvmd.obsfeed import ObservationFeed
from lvmd.procs import stop_group
from lvmd.sequence import stream_of
from lvmd.tables import dump_site_toml
from tests.support.procs import free_port, start_lvmd

pytestmark = pytest.mark.e2e

FAMILY = {"us": "cricket", "lt": "laser tracker", "tx": "rotary laser", "cam": "IR camera", "incl": "inclinometer",
          "imu": "IMU"}


@pytest.mark.parametrize("obs_wire", ["batch", "node"])
def test_workshop(tmp_path, obs_wire):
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
        # epoch mode, whose points combine the families (the scenario's site tracks the probe: dynamic)
        doc = tomllib.loads(site.read_text())
        assert doc["fusion"]["targets"] == {"A": "dynamic", "B": "dynamic"}
        doc["fusion"] = {"mode": "epoch"}
        site.write_text(dump_site_toml(doc))
        bus = Bus("workshop", client_settings(endpoint))
        obs_families, points = set(), []
        samples = {"obsbatch": 0, "obsnode": 0, "parts": 0}
        last_seq: dict = {}
        gaps = []
        lock = threading.Lock()

        def on_obs(observations):  # lvm.obsbatch/1 or lvm.obsnode/1 (lvmd.obsfeed decodes both)
            with lock:
                obs_families.update(o.sensor.split("-")[0] for o in observations)
                for o in observations:
                    prev = last_seq.get(stream_of(o))
                    if prev is not None and o.seq != prev + 1:
                        gaps.append((stream_of(o), prev, o.seq))
                    last_seq[stream_of(o)] = o.seq

        def count(kind):
            def cb(key, payload):
                with lock:
                    samples[kind] += 1
                    if kind == "obsnode":
                        samples["parts"] += len(obsnode.split(payload))
            return cb

        subs = [ObservationFeed(bus, on_obs),
                bus.subscribe(bus.keys.obsbatch("*"), count("obsbatch")),
                bus.subscribe(bus.keys.obsnode("*"), count("obsnode")),
                bus.subscribe(bus.keys.point("*"), lambda k, p: points.append(json.loads(p)))]
        run = start(["run", "--site", str(site), "--obs-wire", obs_wire])
        # 12 s of the node's output, longer until a point of A combines the four families (a loaded
        # machine fuses later: waited for, not slept for)
        t0 = time.monotonic()
        while time.monotonic() < t0 + 40 and (time.monotonic() < t0 + 12 or not _full(points, lock)):
            time.sleep(0.25)
        config = bus.get_json(bus.keys.config)
        for s in subs:
            s.undeclare()
        bus.close()
        out = (stop_group(run, 10), run.stdout.read())[1]
    finally:
        stop_group(sim, 10)
    assert obs_families >= set(FAMILY), (obs_families, out[-2000:])
    print(f"workshop, obs_wire {obs_wire}: {samples}")
    if obs_wire == "node":
        assert samples["obsbatch"] == 0 and samples["obsnode"] > 0, samples
        assert samples["parts"] > samples["obsnode"], "no node sample held more than one device's batch"
    else:
        assert samples["obsnode"] == 0 and samples["obsbatch"] > 0, samples
    # every stream's sequence numbers consecutive: nothing missing on the bus, whichever the wire
    assert not gaps, gaps[:10]
    full = _full(points, lock)
    assert full, out[-2000:]
    print(f"workshop: {len(points)} points; {len(full)} of A combine Cricket, trackers, rotary lasers and "
          f"cameras; largest n_obs {max(p['n_obs'] for p in full)}")
    drivers = {s["driver"] for s in config[0]["sensor"]}
    assert drivers >= {"cricket", "geocom", "emscon", "rlat-can", "wiimote", "pixart-serial", "cia410", "mm7"}


def _full(points: list, lock) -> list:
    """The points of A that combine Cricket, trackers, rotary lasers and cameras."""
    with lock:
        return [p for p in points if p["target"] == "A" and p["x"] is not None
                and {s.split("-")[0] for s in p["sensors"]} >= {"us", "lt", "tx", "cam"}]  # fmt: skip
