"""End to end: `lvmd sim` and `lvmd run` as separate processes over ptys and zenoh on loopback
(free port, multicast scouting off); this test is a third zenoh peer that checks what arrives."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from scipy import stats

from lvmd.bus import Bus, client_settings
from lvmd.model import FusedPoint
from lvmd.procs import stop_group
from tests.support.calibration_e2e import still_tip_nees
from tests.support.procs import start_lvmd

pytestmark = pytest.mark.e2e


_STARTED: list = []


def _start(args):
    p = start_lvmd(*args)
    _STARTED.append(p)  # stopped by the fixture if its set-up fails (else they outlive the test run)
    return p


def _stop(p):
    stop_group(p, 10.0)
    return p.stdout.read()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    try:
        yield from _session(tmp_path_factory)
    except BaseException:
        for p in _STARTED:
            stop_group(p, 10.0)
        raise


def _session(tmp_path_factory):
    from tests.support.procs import free_port
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    d = tmp_path_factory.mktemp("e2e")
    site = d / "site.toml"
    sim = _start(["sim", "--scenario", "mscms1", "--site-out", str(site), "--dir", str(d), "--zenoh", endpoint,
                  "--clean", "--seed", "3", "--unplug", "cricket-A:9:2"])
    t_end = time.time() + 20
    while not site.exists():
        assert sim.poll() is None and time.time() < t_end, "simulator did not write its site file"
        time.sleep(0.05)
    # the default obs_wire (auto): this test is an lvm.obs/1 JSON subscriber, so the node publishes
    # copies beside its batches, and fusion must not fuse them twice
    run = _start(["run", "--site", str(site)])
    bus = Bus("mscms1", client_settings(endpoint))
    rec = {"points": [], "truth": [], "diag": [], "status": [], "alive": [], "obs": []}
    lock = threading.Lock()

    def keep(kind):
        def cb(key, payload):
            with lock:
                rec[kind].append((time.time_ns(), key, json.loads(payload)))
        return cb
    subs = [bus.subscribe(bus.keys.point("*"), keep("points")), bus.subscribe(bus.keys.truth("*"), keep("truth")),
            bus.subscribe(bus.keys.diag("**"), keep("diag")), bus.subscribe(bus.keys.status("*"), keep("status")),
            bus.subscribe(bus.keys.obs("*"), keep("obs"))]
    subs.append(bus.watch_liveliness(lambda dev, up: rec["alive"].append((time.time_ns(), dev, up))))
    watch = _start(["watch", "--connect", endpoint, "--site", "mscms1", "--duration", "6"])
    time.sleep(2.5)
    # bad samples on the bus from a publisher of lvm.obs/1, which says so (lvmd.plainobs): not JSON,
    # and a well-formed observation from an undeclared sensor
    subs.append(bus.announce_plain("e2e-test"))
    time.sleep(0.5)
    bus.put(bus.keys.obs("us-01"), b"{not json")
    good = next(o for _, _, o in rec["obs"])
    bus.put_json(bus.keys.obs("ghost"), {**good, "sensor": "ghost"})
    time.sleep(3.0)
    live_midway = bus.live_devices()
    config = bus.get_json(bus.keys.config)
    devices = subprocess.run([sys.executable, "-m", "lvmd.cli", "devices", "--connect", endpoint, "--site", "mscms1"],
                             capture_output=True, text=True, timeout=30)
    last = subprocess.run([sys.executable, "-m", "lvmd.cli", "watch", "--connect", endpoint, "--site", "mscms1",
                           "--last", "--duration", "0"], capture_output=True, text=True, timeout=30)
    time.sleep(12.0)
    for s in subs:
        s.undeclare()
    bus.close()
    watch_out = _stop(watch)
    run_out = _stop(run)
    sim_out = _stop(sim)
    yield {"rec": rec, "live": live_midway, "config": config, "devices": devices, "run_out": run_out,
           "sim_out": sim_out, "run_rc": run.returncode, "watch_out": watch_out, "last": last}


def test_tip_points_agree_with_truth_within_uncertainty(session):
    rec = session["rec"]
    truth_v = sorted((p["t_ns"], np.array(p["x"]), p["moving"]) for _, _, p in rec["truth"] if p["target"] == "V")
    assert truth_v, session["sim_out"]
    tips = [FusedPoint.from_dict(p) for _, _, p in rec["points"] if p["target"] == "V"]
    assert len(tips) >= 20, session["run_out"][-3000:]
    # compare only where the probe was still over the whole epoch (±0.5 s of truth samples)
    d2 = still_tip_nees(tips, truth_v)
    assert len(d2) >= 10
    inside = np.mean(np.array(d2) <= stats.chi2.ppf(0.99, 3))
    assert inside >= 0.9, (inside, d2)


def test_points_for_A_B_V_and_sensors_named(session):
    targets = {p["target"] for _, _, p in session["rec"]["points"]}
    assert targets == {"A", "B", "V"}
    p = next(p for _, _, p in session["rec"]["points"] if p["target"] == "V" and p["x"] is not None)
    assert all(s.startswith("us-") for s in p["sensors"]) and p["n_obs"] >= 8


def test_liveliness_status_and_config(session):
    assert session["live"] == ["cricket-A", "cricket-B"]
    cfg = session["config"]
    assert cfg and cfg[0]["site"]["name"] == "mscms1" and len(cfg[0]["sensor"]) == 16
    st = [p for _, _, p in session["rec"]["status"] if p["device"] == "cricket-B"]
    assert len(st) >= 8  # one per second at least
    assert st[-1]["connected"] and st[-1]["counters"]["observations"] > 0
    assert session["devices"].returncode == 0 and "cricket-A" in session["devices"].stdout


def test_unplug_replug_within_two_seconds(session):
    rec = session["rec"]
    diag = [(t, p) for t, _, p in rec["diag"]]
    unplug = next(p["t_ns"] for _, p in diag if p.get("event") == "unplugged" and p.get("device") == "cricket-A")
    replug = next(p["t_ns"] for _, p in diag if p.get("event") == "replugged" and p.get("device") == "cricket-A")
    # the daemon says the device is gone: diag event, status and liveliness token
    assert any(p.get("event") == "disconnected" and unplug <= p["t_ns"] < replug for _, p in diag)
    assert any(not p["connected"] for t, _, p in rec["status"] if p["device"] == "cricket-A" and t >= unplug)
    assert any(dev == "cricket-A" and not up and unplug <= t for t, dev, up in rec["alive"])
    assert any(dev == "cricket-A" and up and t >= replug for t, dev, up in rec["alive"])
    # measuring again within 2 s of the device's return
    first = min(t for t, _, o in rec["obs"] if o["raw"]["listener"] == "cricket-A" and t > replug)
    a_times = sorted(t for t, _, o in rec["obs"] if o["raw"]["listener"] == "cricket-A")
    gap = max(b - a for a, b in zip(a_times, a_times[1:]))
    print(f"cricket-A unplugged for {(replug - unplug) / 1e9:.2f} s; measuring again "
          f"{(first - replug) / 1e9:.3f} s after replug; longest gap in its observations {gap / 1e9:.2f} s")
    assert (first - replug) / 1e9 < 2.0
    # the other device never stopped, the daemon never exited
    assert session["run_rc"] in (0, -15)
    b_during = [t for t, _, o in rec["obs"] if o["raw"]["listener"] == "cricket-B" and unplug < t < replug]
    assert len(b_during) > 5


def test_watch_prints_points(session):
    lines = [l for l in session["watch_out"].splitlines() if "  V " in l and " mm " in l]
    assert lines, session["watch_out"]


def test_bad_bus_samples_are_reported(session):
    diag = [p for _, _, p in session["rec"]["diag"] if p.get("event") in ("rejected_input", "unknown_sensor")]
    assert any("not valid JSON" in p["error"] and p["key"].endswith("/obs/us-01") for p in diag)
    assert any(p.get("sensor") == "ghost" for p in diag)
    assert session["run_rc"] in (0, -15)  # the daemon is still alive and stopped cleanly


def test_watch_last_prints_each_targets_newest_point_at_once(session):
    """--duration 0: nothing live, only the fusion node's answer to the point query."""
    out = session["last"].stdout
    targets = {line.split()[1] for line in out.splitlines() if " mm " in line or "no point" in line}
    assert {"A", "B", "V"} <= targets, out + session["last"].stderr


def test_no_observation_is_lost_on_loopback(session):
    """Sequence numbers per stream have no gap at the fusion node (publishers block, never drop;
    the unplugged listener's streams pause and go on: its supervisor keeps counting)."""
    status = [p for _, k, p in session["rec"]["status"] if k.endswith("/status/fusion")]
    seq = status[-1]["sequence"]
    streams = {k: v for k, v in seq.items() if not k.startswith("ghost")}
    assert len(streams) >= 8 and all(v["missing"] == 0 and v["resets"] == 0 and v["duplicates"] == 0
                                     for v in streams.values()), streams
    assert sum(v["received"] for v in streams.values()) > 200
    assert not [p for _, _, p in session["rec"]["diag"] if p.get("event") == "seq_gap"]
