"""Issue 12's user story on seed 003 §4's acquisition, through every family's real protocol:
`lvmd sim --scenario workshop-cal` (cameras over HID streams and a pty, two laser trackers over a
pty and TCP, rotary lasers and the probe's inclinometer over socketcand, Cricket beacons over
ptys; poses off like a drawing's but lt-1's) → `lvmd calibrate --live` (guided through the twelve
plate acquisitions, one network adjustment with the plate's lengths and the inclinometer) →
`lvmd run` on the calibrated site. Every estimated sensor lands on its true position within its
own covariance (the sum of position NEES inside its χ²(3n) band at 99.9 %)."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from scipy.stats import chi2

from lvmd.site import load_site
from tests.support.calibration_e2e import run_accepts, sim_and_calibrate

pytestmark = pytest.mark.e2e


def test_workshop_cal_sim_calibrate_live_run(tmp_path):
    cal, _ = sim_and_calibrate(tmp_path, "workshop-cal", ("--clean", "--seed", "7"), duration_s=200.0)
    assert cal.returncode == 0, cal.stderr[-3000:]
    assert "captured s12" in cal.stderr and "hold the probe still" in cal.stderr, cal.stderr[-3000:]
    rep = json.loads((tmp_path / "r.json").read_text())
    t = tomllib.loads((tmp_path / "truth.toml").read_text())
    assert rep["converged"], cal.stderr[-3000:]
    # the simulated cameras' false blobs are gross outliers (|w| up to 570 in a run where they were
    # only flagged: NEES 465 against 141): the plan's default robust solve sets them aside
    assert rep["robust"] and "data snooping:" in cal.stderr
    assert set(rep["held_sensors"]) >= set(t["held"])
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
    check = run_accepts(tmp_path / "cal.toml")
    assert check.returncode == 0, check.stderr
