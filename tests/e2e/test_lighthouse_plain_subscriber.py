"""Issue 31 item 3 with the project's rule that what lvmd publishes is readable by zenoh alone: a
program that imports zenoh and the standard library only subscribes to `lvm/@v1/<site>/obs/**`
while `lvmd replay --usbmon` publishes the Lighthouse 2 capture at its recorded pace, and reads
lvm.obs/1 `angles` observations with the issue's `raw.lighthouse` form and the tracker's `tilt`."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from lvmd.procs import free_port, stop_group
from tests.support.plain_zenoh import PEER_SESSION

CAPTURE = Path(__file__).resolve().parents[1] / "data" / "lighthouse" / "lh2_test_cal.pcap.gz"
SITE = "lighthouse-lh2_test_cal"

OBSERVER = PEER_SESSION + r"""
seen = {"angles": 0, "tilt": 0}
bad, example = [], {}

def on_obs(sample):
    try:
        o = json.loads(sample.payload.to_bytes())
        assert o["schema"] == "lvm.obs/1" and str(sample.key_expr) == f"lvm/@v1/{site}/obs/" + o["sensor"]
        names = ("theta", "phi") if o["kind"] == "angles" else ("roll", "pitch")
        assert all(isinstance(o[k], float) for k in names)
        assert len(o["cov"]) == 2 and all(len(row) == 2 for row in o["cov"])
        if o["kind"] == "angles":
            lh = o["raw"]["lighthouse"]
            assert lh["gen"] == 2 and o["sensor"] == f"lh2-{lh['channel']}"
            assert o["target"] == f"{lh['serial']}:{lh['sensor']}"
            assert sorted(h["plane"] for h in lh["hits"]) == [0, 1]
            assert all(isinstance(h["timecode"], int) and abs(h["angle"]) < 3.2 for h in lh["hits"])
        else:
            assert o["kind"] == "tilt" and o["target"] == o["sensor"].rsplit(":", 1)[0]
    except Exception as e:
        bad.append(repr(e))
        return
    with lock:
        seen[o["kind"]] += 1
        example.setdefault(o["kind"], o["sensor"])

sub = session.declare_subscriber(f"lvm/@v1/{site}/obs/**", on_obs)
time.sleep(float(sys.argv[3]))
sub.undeclare()
session.close()
print(json.dumps({"seen": seen, "bad": bad[:5], "example": example,
                  "lvmd_imported": any(m == "lvmd" or m.startswith("lvmd.") for m in sys.modules)}))
"""


def test_a_zenoh_only_subscriber_reads_a_replayed_capture(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "replay.log"
    with open(log, "w") as out:
        replay = subprocess.Popen([sys.executable, "-m", "lvmd.cli", "replay", "--usbmon", str(CAPTURE), "--pace",
                                   "recorded", "--listen", ep], stdout=out, stderr=subprocess.STDOUT,
                                  start_new_session=True)  # fmt: skip
    try:
        t_end = time.monotonic() + 60
        while "Ctrl-C stops" not in log.read_text():
            assert replay.poll() is None and time.monotonic() < t_end, log.read_text()
            time.sleep(0.1)
        res = subprocess.run([sys.executable, "-I", "-c", OBSERVER, ep, SITE, "4.0"], capture_output=True, text=True,
                             timeout=60, cwd=tmp_path)  # fmt: skip
    finally:
        stop_group(replay, 10.0)
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout)
    assert not r["lvmd_imported"] and not r["bad"], r
    # the capture's tracker: a few hundred photodiode-revolutions and its IMU's 250 samples a second
    assert r["seen"]["angles"] > 200 and r["seen"]["tilt"] > 100, (r, log.read_text()[-2000:])
