"""Issue 12's user story on seed 003 §4's acquisition, through every family's real protocol:
`lvmd sim --scenario workshop-cal` (cameras over HID streams and a pty, two laser trackers over a
pty and TCP, rotary lasers and the probe's inclinometer over socketcand, Cricket beacons over
ptys; poses off like a drawing's but lt-1's) → `lvmd calibrate --live` (guided through the twelve
plate acquisitions, one network adjustment with the plate's lengths and the inclinometer) →
`lvmd run` on the calibrated site. Every estimated sensor lands on its true position within its
own covariance (the sum of position NEES inside its χ²(3n) band at 99.9 %)."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest
from scipy.stats import chi2

from lvmd.procs import free_port, stop_group
from lvmd.site import load_site
from tests.e2e.test_calibrate_mscms1 import _wait
from tests.support.procs import start_lvmd

pytestmark = pytest.mark.e2e


def test_workshop_cal_sim_calibrate_live_run(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    site, plan, truth = tmp_path / "site.toml", tmp_path / "plan.toml", tmp_path / "truth.toml"
    sim = start_lvmd("sim", "--scenario", "workshop-cal", "--clean", "--seed", "7", "--site-out", str(site),
                     "--plan-out", str(plan), "--truth-out", str(truth), "--dir", str(tmp_path / "dev"), "--zenoh", ep)
    try:
        _wait(plan, sim, seconds=40.0)
        cal = subprocess.run([sys.executable, "-m", "lvmd.cli", "calibrate", "--site", str(site), "--plan", str(plan),
                              "--live", "--site-out", str(tmp_path / "cal.toml"), "--report", str(tmp_path / "r.json"),
                              "--duration", "100"], capture_output=True, text=True, timeout=240)
    finally:
        stop_group(sim)
    assert cal.returncode == 0, cal.stderr[-3000:]
    assert "captured s12" in cal.stderr and "hold the probe still" in cal.stderr, cal.stderr[-3000:]
    rep = json.loads((tmp_path / "r.json").read_text())
    t = tomllib.loads(truth.read_text())
    assert rep["converged"], cal.stderr[-3000:]
    assert rep["held_sensors"] == sorted(t["held"]) or set(rep["held_sensors"]) >= set(t["held"])
    assert rep["guidance"]["missing"] == []
    true = {s["id"]: np.array(s["position"]) for s in t["sensor"]}
    calibrated = load_site(tmp_path / "cal.toml")
    nees, n = 0.0, 0
    for sid in rep["sensors"]:
        e = calibrated.sensors[sid].position - true[sid]
        nees += float(e @ np.linalg.solve(calibrated.sensors[sid].pose_cov[:3, :3], e))
        n += 1
    assert n == 31
    assert nees < chi2.ppf(0.999, 3 * n), (nees, rep["s0"])
    check = subprocess.run([sys.executable, "-m", "lvmd.cli", "run", "--site", str(tmp_path / "cal.toml"),
                            "--role", "fuse", "--listen", f"tcp/127.0.0.1:{free_port()}", "--duration", "1"],
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stderr
