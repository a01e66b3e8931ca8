"""Book §5.5.4 through the real Cricket protocol (issue 12): `lvmd sim --scenario mscms1-cal`
serves the artefact's five listeners over ptys, with 8 beacons at random on the ceiling off like a
drawing's; `lvmd calibrate --live --method mscms1-anchored` runs the drivers, guides through the
7 placements and solves procedure 1 on the placements' tracker-measured poses, writing the
calibrated site; the beacons land on the truth within their own covariance (NEES in its χ²(3N)
band: --clean, since the late-cycle errors are a bias the Cricket's stated σ does not cover,
docs/calibration.md), and `lvmd run` accepts the calibrated site. The plan's own method
(procedure 3) is solved on every captured station along the way ("every node localised")."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from scipy.stats import chi2

from lvmd.site import load_site
from tests.support.calibration_e2e import run_accepts, sim_and_calibrate

pytestmark = pytest.mark.e2e


def test_sim_book_session_calibrate_live_planar_then_run(tmp_path):
    cal, _ = sim_and_calibrate(tmp_path, "mscms1-cal", ("--nodes", "8", "--hold", "5", "--seed", "3", "--clean"),
                               ("--method", "mscms1-anchored"), duration_s=90.0)
    assert cal.returncode == 0, cal.stderr[-3000:]
    assert "hold the artefact still" in cal.stderr and "captured s7" in cal.stderr
    assert "every node localised" in cal.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["method"] == "mscms1-anchored" and rep["datum"] == "fixed" and rep["converged"]
    assert rep["rejected"] == {} and len(rep["sensors"]) == 8 and rep["global_test"]["passed"], rep["s0"]
    true = {s["id"]: np.array(s["position"]) for s in tomllib.loads((tmp_path / "truth.toml").read_text())["sensor"]}
    calibrated = load_site(tmp_path / "cal.toml")
    nees = 0.0
    for sid, x in true.items():
        e = calibrated.sensors[sid].position - x
        nees += float(e @ np.linalg.solve(calibrated.sensors[sid].pose_cov, e))
    assert chi2.ppf(0.0005, 24) < nees < chi2.ppf(0.9995, 24), nees
    check = run_accepts(tmp_path / "cal.toml")
    assert check.returncode == 0, check.stderr
