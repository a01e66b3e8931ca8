"""Book §5.6 through the cameras' real protocols (issue 12): `lvmd sim --scenario cameras-cal`
(11 Wii Remote HID report streams and a PixArt pty; each camera with its own lens, the site file
with the nominal one and a drawing's poses) → `lvmd calibrate --live` (method cameras: 15
parameters per camera from the marker walk, frame and scale from the artefact's three markers) →
`lvmd run` on the calibrated site. The cameras' positions land on the truth within their own
covariance (summed NEES inside χ²(36) at 99.9 %) and every focal length and principal point
within 4σ of its true value."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest
from scipy.stats import chi2

from lvmd.sensors.camera import CameraModel
from lvmd.site import load_site
from tests.support.calibration_e2e import run_accepts, sim_and_calibrate

pytestmark = pytest.mark.e2e


def test_cameras_cal_sim_calibrate_live_run(tmp_path):
    cal, _ = sim_and_calibrate(tmp_path, "cameras-cal", ("--clean", "--seed", "3"), duration_s=110.0)
    assert cal.returncode == 0, cal.stderr[-3000:]
    assert "captured s63" in cal.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["method"] == "cameras" and rep["converged"]
    true = {s["id"]: s for s in tomllib.loads((tmp_path / "truth.toml").read_text())["sensor"]}
    out = load_site(tmp_path / "cal.toml")
    nees = 0.0
    for sid, t in true.items():
        s = out.sensors[sid]
        e = s.position - np.array(t["position"])
        nees += float(e @ np.linalg.solve(s.pose_cov[:3, :3], e))
        lens, sig = CameraModel.from_params(s.params["camera"]), rep["sensors"][sid]["sigma_internal"]
        assert abs(lens.f[0] - t["f"]) < 4 * sig["f"], (sid, lens.f[0], t["f"], sig["f"])
        assert abs(lens.c[0] - t["c"][0]) < 4 * sig["cu"] and abs(lens.c[1] - t["c"][1]) < 4 * sig["cv"], sid
    assert nees < chi2.ppf(0.999, 36), (nees, rep["s0"])
    check = run_accepts(tmp_path / "cal.toml")
    assert check.returncode == 0, check.stderr
