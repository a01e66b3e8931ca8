"""Recording and replay (issue 5 item 6): a live simulated session recorded by `lvmd record` replays
through the drivers to the same observations, disconnects included, published on zenoh as live
(the replay transports alone: tests/unit/lvmd/test_record_replay.py)."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import pytest

from lvmd.procs import stop_group
from tests.support.procs import free_port, start_lvmd


def _wait_for(path: Path, proc, seconds: float = 20.0) -> None:
    t_end = time.monotonic() + seconds
    while not path.exists():
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < t_end, f"{path} did not appear"
        time.sleep(0.1)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """9 s of the MScMS-I simulator recorded by `lvmd record`, listener A unplugged for 1 s at 4 s and
    again at 8 s after the simulator started: the recorder takes 2–3 s to start on a loaded host (an
    unplug at 2 s fell before it), more while the suite's other workers run, and one of the two
    unplugs is then still inside the recording."""
    d = tmp_path_factory.mktemp("rec")
    site = d / "site.toml"
    sim = start_lvmd("sim", "--scenario", "mscms1", "--site-out", str(site), "--dir", str(d),
                     "--zenoh", f"tcp/127.0.0.1:{free_port()}", "--unplug", "cricket-A:4:1.0",
                     "--unplug", "cricket-A:8:1.0")
    try:
        _wait_for(site, sim)
        rec = start_lvmd("record", "--site", str(site), "--out", str(d / "rec"), "--duration", "9")
        out, _ = rec.communicate(timeout=60)
        assert rec.returncode == 0, out
    finally:
        stop_group(sim)
    return d / "rec"


def test_a_recorded_session_replays_to_the_recorded_observations(recorded):
    from lvmd.record import _load, replay_device
    site, recs = _load(recorded)
    header, _ = recs["cricket-A"]
    assert header["driver"] == "cricket" and header["device"] == "cricket-A" and header["settings"] == {"target": "A"}
    live = [json.loads(line) for line in (recorded / "observations.jsonl").read_text().splitlines()]
    for dev, (_, events) in recs.items():
        link = replay_device(site, dev, events)
        mine = [o for o in live if o["raw"]["listener"] == dev]
        assert len(link.obs) == len(mine) > 10
        for o, r in zip(link.obs, mine):
            assert (o.sensor, o.values["d"], o.raw["tof_us"], o.t_device) == (r["sensor"], r["d"], r["raw"]["tof_us"],
                                                                            r["t_device"])
            assert o.t_ns == r["t_ns"]  # the driver stamped live with the recorded time (RecordingIO.now_ns)
        if dev == "cricket-A":   # the unplug is in the recording, and replays as a lost device
            assert link.counters["disconnects"] >= 1 and link.counters["connects"] >= 2
            assert any(e["ev"] == "error" for e in events)


def test_replay_twice_gives_identical_points_and_publishes_as_live(recorded, tmp_path):
    from lvmd.record import replay
    a, b = io.StringIO(), io.StringIO()
    replay(str(recorded), points_out=a)
    replay(str(recorded), points_out=b)
    assert a.getvalue() == b.getvalue() and a.getvalue().count("\n") > 5
    # --pace recorded publishes observations and points on zenoh while it runs
    from lvmd.bus import Bus, client_settings
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = start_lvmd("replay", str(recorded), "--pace", "recorded", "--listen", ep,
                      "--points-out", str(tmp_path / "p.jsonl"))
    got = {"obs": 0, "point": 0}
    try:
        bus = None
        t_end = time.monotonic() + 10
        while bus is None:
            try:
                bus = Bus("mscms1", client_settings(ep))
            except Exception:  # noqa: BLE001 - the replay's peer is not listening yet
                assert time.monotonic() < t_end
                time.sleep(0.2)
        subs = [bus.subscribe(bus.keys.obs("*"), lambda k, p: got.__setitem__("obs", got["obs"] + 1)),
                bus.subscribe(bus.keys.point("*"), lambda k, p: got.__setitem__("point", got["point"] + 1))]
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        for s in subs:
            s.undeclare()
        bus.close()
    finally:
        stop_group(proc)
    assert got["obs"] > 20 and got["point"] > 0
    assert (tmp_path / "p.jsonl").read_text().count("\n") > 0
