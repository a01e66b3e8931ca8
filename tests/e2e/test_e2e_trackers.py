"""End to end: `lvmd sim --scenario geocom|emscon` and `lvmd run` as separate processes, zenoh on
a free loopback port; points against the truth key; unplug and replug of the serial device."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from lvmd.bus import Bus, client_settings
from lvmd.pointbatch import PointFeed
from lvmd.procs import stop_group
from tests.support.procs import free_port, start_lvmd

pytestmark = pytest.mark.e2e


def _start(args):
    return start_lvmd(*args)


@pytest.mark.parametrize("scenario, unplug", [("geocom", ["--unplug", "geocom-1:5:1.5"]), ("emscon", [])])
def test_tracker_end_to_end(tmp_path, scenario, unplug):
    """GeoCOM over a pty (with a pulled and re-inserted adapter) and emScon over TCP."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    site = tmp_path / "site.toml"
    sim = _start(["sim", "--scenario", scenario, "--site-out", str(site), "--dir", str(tmp_path),
                  "--zenoh", endpoint, "--clean", *unplug])
    try:
        t_end = time.time() + 20
        while not site.exists():
            assert sim.poll() is None and time.time() < t_end
            time.sleep(0.05)
        # this test reads lvm.obs/1 JSON; emscon's points go as lvm.pointbatch/1 with lvm.point/1 copies
        point_wire = "both" if scenario == "emscon" else "json"
        run = _start(["run", "--site", str(site), "--obs-wire", "both", "--point-wire", point_wire])
        bus = Bus(scenario, client_settings(endpoint))
        rec = {"point": [], "truth": [], "diag": [], "obs": [], "point_json": []}
        lock = threading.Lock()

        def keep(kind):
            def cb(key, payload):
                with lock:
                    rec[kind].append((time.time_ns(), json.loads(payload)))
            return cb

        def keep_points(points):
            with lock:
                rec["point"] += [(time.time_ns(), p) for p in points]
        subs = [PointFeed(bus, keep_points), bus.subscribe(bus.keys.truth("*"), keep("truth")),
                bus.subscribe(bus.keys.diag("**"), keep("diag")), bus.subscribe(bus.keys.obs("*"), keep("obs")),
                bus.subscribe(bus.keys.point("*"), keep("point_json"))]
        time.sleep(11.0)
        for s in subs:
            s.undeclare()
        bus.close()
        run_out = (stop_group(run, 10), run.stdout.read())[1]
    finally:
        stop_group(sim, 10)
    pts = [p for _, p in rec["point"] if p["target"] == "R1" and p["x"] is not None]
    assert len(pts) > 60, run_out[-2000:]
    # through PointFeed every point once, whichever the wire; a plain lvm.point/1 subscriber sees
    # the same points (in "both" as the copies); the two subscriptions start and end a moment apart
    feed_t = [p["t_ns"] for _, p in rec["point"]]
    json_t = {p["t_ns"] for _, p in rec["point_json"]}
    assert len(feed_t) == len(set(feed_t)), "a point arrived twice"
    assert len(json_t.symmetric_difference(feed_t)) <= 10, (len(json_t), len(feed_t))
    truth = sorted((p["t_ns"], np.array(p["x"])) for _, p in rec["truth"])
    tt = np.array([t for t, _ in truth])
    xs = np.array([x for _, x in truth])
    # the reflector moves at ≈ 52 mm/s: compare with the truth interpolated at the point's time
    errs = []
    for p in pts:
        xt = np.array([np.interp(p["t_ns"], tt, xs[:, k]) for k in range(3)])
        errs.append(np.linalg.norm(np.array(p["x"]) - xt))
    print(f"{scenario} median |x − truth| = {np.median(errs) * 1e3:.3f} mm over {len(errs)} points")
    assert np.median(errs) < 2e-4, np.median(errs)   # σ ≈ 10–20 µm plus ~ms of host-clock timing at 52 mm/s
    if not unplug:
        return
    diag = [p for _, p in rec["diag"]]
    replug = next(p["t_ns"] for p in diag if p.get("event") == "replugged")
    assert any(p.get("event") == "disconnected" and p["t_ns"] < replug for p in diag)
    first = min(t for t, _ in rec["obs"] if t > replug)
    print(f"geocom measuring again {(first - replug) / 1e9:.2f} s after replug")
    assert (first - replug) / 1e9 < 2.0
