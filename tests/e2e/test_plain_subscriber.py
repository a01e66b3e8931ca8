"""Issue 34 item 1: a program that uses zenoh alone (no lvmd import, its own process) and subscribes
to `lvm/@v1/<site>/obs/**` receives lvm.obs/1 observations of every sensor kind of the workshop
within 2 s of subscribing, from a node with the default `obs_wire` ("auto") or "node"; before it
subscribes and after it leaves, the node publishes no copies (its devices' `plain_copies`
counters, read from their status samples by the same zenoh-only program, do not move)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from lvmd.procs import free_port, stop_group
from tests.support.plain_zenoh import PEER_SESSION

WITHIN_S = 2.0

#: The observer: zenoh and the standard library only. It prints one JSON object.
OBSERVER = PEER_SESSION + r"""
copies = {}  # device -> plain_copies counter, newest status sample

def on_status(sample):
    st = json.loads(sample.payload.to_bytes())
    with lock:
        copies[st["device"]] = st.get("counters", {}).get("plain_copies", 0)

def snapshot(wait_s):
    time.sleep(wait_s)  # status samples come every second
    with lock:
        return dict(copies)

status_sub = session.declare_subscriber(f"lvm/@v1/{site}/status/*", on_status)
before = [snapshot(1.5), snapshot(1.2)]
first = {}
bad = []
t_sub = time.monotonic()

def on_obs(sample):
    try:
        o = json.loads(sample.payload.to_bytes())
        assert o["schema"] == "lvm.obs/1" and str(sample.key_expr).endswith("/obs/" + o["sensor"])
        assert o["kind"] in ("distance", "angles", "hybrid", "tilt") and isinstance(o["cov"], list)
    except Exception as e:
        bad.append(repr(e))
        return
    with lock:
        first.setdefault(o["kind"], time.monotonic() - t_sub)

obs_sub = session.declare_subscriber(f"lvm/@v1/{site}/obs/**", on_obs)
time.sleep(3.0)
obs_sub.undeclare()
after = [snapshot(1.5), snapshot(1.2)]
status_sub.undeclare()
session.close()
print(json.dumps({"first_s": first, "bad": bad[:5], "before": before, "after": after,
                  "lvmd_imported": any(m == "lvmd" or m.startswith("lvmd.") for m in sys.modules)}))
"""


@pytest.mark.parametrize("obs_wire", [None, "node"])  # the default ("auto"), and one sample per node flush
def test_a_zenoh_only_subscriber_gets_every_sensor_kind_and_costs_nothing_when_gone(tmp_path, obs_wire):
    ep = f"tcp/127.0.0.1:{free_port()}"
    site = tmp_path / "site.toml"

    def lvmd(name: str, *args: str) -> subprocess.Popen:
        with open(tmp_path / f"{name}.log", "w") as out:
            return subprocess.Popen([sys.executable, "-m", "lvmd.cli", *args], stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True)

    procs = [lvmd("sim", "sim", "--scenario", "workshop", "--site-out", str(site), "--dir", str(tmp_path / "dev"),
                  "--zenoh", ep)]
    try:
        t_end = time.monotonic() + 60
        while not site.exists():
            assert procs[0].poll() is None and time.monotonic() < t_end, (tmp_path / "sim.log").read_text()
            time.sleep(0.1)
        procs.append(lvmd("run", "run", "--site", str(site), *(["--obs-wire", obs_wire] if obs_wire else [])))
        while "Ctrl-C stops" not in (tmp_path / "run.log").read_text():
            assert procs[1].poll() is None and time.monotonic() < t_end, (tmp_path / "run.log").read_text()
            time.sleep(0.1)
        time.sleep(2.0)  # the devices connected and sending
        res = subprocess.run([sys.executable, "-I", "-c", OBSERVER, ep, "workshop"], capture_output=True, text=True,
                             timeout=60, cwd=tmp_path)
    finally:
        for p in reversed(procs):
            stop_group(p, 10.0)
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout)
    assert not r["lvmd_imported"]
    assert not r["bad"], r["bad"]
    assert set(r["first_s"]) == {"distance", "angles", "hybrid", "tilt"}, r
    assert max(r["first_s"].values()) <= WITHIN_S, r["first_s"]
    # nothing extra while nobody subscribes: the counters hold still before and after
    b0, b1 = r["before"]
    a0, a1 = r["after"]
    assert b0 and b1 and a0 and a1, r
    assert all(b1.get(d, 0) == 0 for d in b1), r["before"]
    assert any(a0.get(d, 0) > 0 for d in a0), r["after"]  # it did publish copies while subscribed
    assert all(a1.get(d, 0) == a0.get(d, 0) for d in a0), r["after"]
