"""The calibration user story through the real Cricket protocol (issue 12): `lvmd sim --scenario
mscms1-probe-cal` serves the listeners over ptys with beacons off like a drawing's and writes the plan
and the truth; `lvmd calibrate --live` runs the site's drivers itself, guides through the stations
and writes the calibrated site; every estimated beacon lands within its own covariance of the
truth (χ²₃ at 99.9 %), the adjustment's global test passes, and `lvmd run` on the calibrated site,
with the simulator going on, fuses tips whose covariance carries the calibration's: ≥ 90 % of the
tips held still within χ²₃'s 99 % of the truth. (Twelve 2-second stations at one height leave U(k=2) ≈ 6–13 cm: honest, and no better than
the drawing's ±5 cm; the counts of seed 003 eq. 8 say "enough" all the same — docs/calibration.md.)"""

from __future__ import annotations

import json
import time
import tomllib

import numpy as np
import pytest
from scipy.stats import chi2

from lvmd.procs import stop_group
from lvmd.site import load_site
from tests.support.calibration_e2e import sim_and_calibrate, still_tip_nees
from tests.support.procs import start_lvmd

pytestmark = pytest.mark.e2e


def test_sim_calibrate_live_run(tmp_path):
    cal, measured = sim_and_calibrate(tmp_path, "mscms1-probe-cal", ("--clean", "--seed", "5", "--duration", "115"),
                                      duration_s=72.0, then=lambda ep: _measure_on(tmp_path / "cal.toml", ep, 25.0))
    assert cal.returncode == 0, cal.stderr[-3000:]
    assert "captured s1" in cal.stderr and "hold the probe still" in cal.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["converged"] and rep["held_sensors"] == ["us-01", "us-04", "us-13"]
    assert rep["global_test"]["passed"] and rep["guidance"]["missing"] == []
    true = {s["id"]: np.array(s["position"]) for s in tomllib.loads((tmp_path / "truth.toml").read_text())["sensor"]}
    calibrated = load_site(tmp_path / "cal.toml")
    nees = []
    for sid, s in calibrated.sensors.items():
        if sid in rep["held_sensors"]:
            continue
        e = s.position - true[sid]
        nees.append(float(e @ np.linalg.solve(s.pose_cov, e)))
        assert nees[-1] < 16.27, (sid, e)
    assert len(nees) == 13
    # then measuring on the calibrated site, its poses' covariance carried into every tip: the tips
    # held still against the truth, as tests/e2e/test_e2e.py judges them on the true site
    tips, truth_v, run_out = measured
    d2 = still_tip_nees(tips, truth_v)
    assert len(d2) >= 10, run_out[-3000:]
    inside = np.mean(np.array(d2) <= chi2.ppf(0.99, 3))
    assert inside >= 0.9, (inside, d2)


def _measure_on(site, ep: str, seconds: float):
    """`lvmd run` on `site` for `seconds` while the simulator goes on: its tips V and the truth of V."""
    import threading

    from lvmd.bus import Bus, client_settings
    from lvmd.model import FusedPoint

    run = start_lvmd("run", "--site", str(site))
    bus = Bus(load_site(site).name, client_settings(ep))
    rec: dict[str, list] = {"points": [], "truth": []}
    lock = threading.Lock()

    def keep(kind):
        def cb(key, payload):
            with lock:
                rec[kind].append(json.loads(payload))
        return cb

    subs = [bus.subscribe(bus.keys.point("V"), keep("points")), bus.subscribe(bus.keys.truth("V"), keep("truth"))]
    time.sleep(seconds)
    for sub in subs:
        sub.undeclare()
    bus.close()
    stop_group(run)
    out = run.stdout.read() if run.stdout else ""
    tips = [FusedPoint.from_dict(p) for p in rec["points"]]
    truth_v = sorted((p["t_ns"], np.array(p["x"]), p["moving"]) for p in rec["truth"])
    return tips, truth_v, out
