"""Method `cameras` (book §5.6): single-marker self-calibration of an IR camera network — every
camera's 15 parameters (9 internal, 6 external) and every marker position in one bundle of the
cameras' pixels, frame and scale from the 3-marker artefact's markers at known positions. Noise-
free recovery from a drawing's poses and a nominal lens; the refusals of §5.6; honest position
covariance over replications; reflections found by data snooping."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from lvmd.calibration.cameras import NAMES, Cameras, camera_vector
from lvmd.calibration.plan import parse_plan
from lvmd.calibration.stations import CalibrationError
from lvmd.geometry import rotation
from lvmd.model import Observation
from lvmd.sensors.camera import CameraModel
from lvmd.site import parse_site

T0 = 1_700_000_000_000_000_000
NOMINAL = {"size": [1024, 768], "f": [1236.0, 1236.0], "c": [512.0, 384.0], "skew": 0.0, "k": [0.0] * 5, "sigma_px": 0.5}
ARTEFACT = [(2.75, 2.25, 1.0), (3.35, 2.25, 1.0), (2.75, 2.85, 1.0)]  # the 3 markers, the user frame's


def _look_at(C, target):
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross([0, 0, 1.0], z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    return np.array([np.arctan2(-R[1, 2], R[2, 2]), np.arcsin(R[0, 2]), np.arctan2(-R[0, 1], R[0, 0])])


def _session(seed, n_cams=6, n_points=150, noise=True, reflections=0.0, perturb=(0.05, np.radians(2)), priors=True):
    rng = np.random.default_rng(seed)
    cams = []
    for k in range(n_cams):
        a = 2 * np.pi * k / n_cams
        C = np.array([3.0 + 3.2 * np.cos(a), 2.5 + 2.7 * np.sin(a), 2.8])
        true = CameraModel(f=(1236.0 * (1 + rng.uniform(-0.02, 0.02)),) * 2, c=(512 + rng.uniform(-8, 8), 384 + rng.uniform(-8, 8)),
                           skew=0.0, k=(rng.uniform(-0.08, 0.02), rng.uniform(-0.02, 0.02), 0.0, 0.0, 0.0))
        cams.append((f"cam-{k + 1}", C, _look_at(C, [3.0, 2.5, 1.2]), true))
    site = parse_site({"site": {"name": "cams"}, "sensor": [
        {"id": sid, "kind": "angles", "position": [float(v) for v in C + rng.uniform(-1, 1, 3) * perturb[0]],
         "rotation": [float(v) for v in ang + rng.uniform(-1, 1, 3) * perturb[1]],
         "sigma": {"theta": 1e-3, "phi": 1e-3}, "camera": NOMINAL} for sid, C, ang, _ in cams]}, "cams.toml")
    nominal = CameraModel.from_params(NOMINAL)
    points = [np.array(p) for p in ARTEFACT] + [np.array([rng.uniform(1.8, 4.2), rng.uniform(1.4, 3.6), rng.uniform(0.4, 2.0)])
                                                 for _ in range(n_points)]
    stations, obs = [], []
    for k, X in enumerate(points):
        t0 = T0 + 2 * k * 10**8
        st = {"id": f"s{k + 1}", "body": "marker", "t_start_ns": t0, "t_end_ns": t0 + 10**8}
        if k < 3:
            st["pose"] = [float(v) for v in X] + [0.0, 0.0, 0.0]
        stations.append(st)
        for sid, C, ang, true in cams:
            loc = rotation(*ang).T @ (X - C)
            if loc[2] <= 0.3:
                continue
            uv = true.project(loc)
            if not true.in_view(uv):
                continue
            if noise:
                uv = np.round(uv + rng.normal(0, 0.5, 2))
            if rng.random() < reflections:
                uv = uv + rng.choice([-1, 1], 2) * rng.uniform(15, 60, 2)
            a, c = nominal.pixels_to_angles(uv, np.eye(2) * (0.25 + 1 / 12))
            obs.append(Observation("cams", sid, "M", t0 + 5 * 10**7, 0, "angles", {"theta": float(a[0]), "phi": float(a[1])},
                                   c, {"u": float(uv[0]), "v": float(uv[1])}))
    plan = parse_plan({"calibration": {"method": "cameras", "datum": "fixed", "estimate": ["cam-*"],
                                       "body": [{"id": "marker", "targets": {"M": [0.0, 0.0, 0.0]}}], "station": stations}}, "p")
    truth = {sid: np.concatenate([C, ang, [true.f[0], true.c[0], true.c[1], true.skew], true.k]) for sid, C, ang, true in cams}
    return Cameras(site, plan, obs, priors=priors), truth


def test_noise_free_pixels_give_every_camera_parameter_back():
    cal, truth = _session(1, noise=False, priors=False)  # no priors: the truth is the minimum
    sol = cal.solve()
    assert sol.converged and sol.chi2 < 1e-10
    for sid, c in cal.layout.camera_col.items():
        # every parameter to a thousandth of its own σ (that of 0.5 px pixels): the focal length and
        # the depth along the optical axis trade against each other, so "exact" is relative to them
        e = sol.x[c : c + 15] - truth[sid]
        assert float(e @ np.linalg.solve(sol.Q[c : c + 15, c : c + 15], e)) < 1e-6, (sid, e)
        assert np.abs(e[:3]).max() < 1e-4 and abs(e[6]) < 1e-2, (sid, e)


def test_fewer_than_three_cameras_or_no_known_marker_are_refused():
    cal, _ = _session(2, n_points=20, noise=False)
    obs = [o for o, _ in cal.obs]
    with pytest.raises(CalibrationError, match="≥ 3 cameras"):
        Cameras(cal.site, replace(cal.plan, estimate=["cam-1", "cam-2"]), obs)
    with pytest.raises(CalibrationError, match="known `pose`"):
        Cameras(cal.site, replace(cal.plan, stations=[replace(s, pose=None) for s in cal.plan.stations]), obs)


@pytest.mark.slow
def test_camera_positions_are_honest_over_replications():
    """Each camera's position error against its own 3×3 covariance, summed over the cameras of 5
    sessions: χ²(3 · 30) at 99.9 %; σ̂0 near 1 in each."""
    total, dof = 0.0, 0
    for seed in range(5):
        cal, truth = _session(10 + seed)
        sol = cal.solve()
        assert sol.converged and 0.85 < sol.s0 < 1.15, sol.s0
        for sid, c in cal.layout.camera_col.items():
            e = sol.x[c : c + 3] - truth[sid][:3]
            total += float(e @ np.linalg.solve(sol.Q[c : c + 3, c : c + 3], e))
            dof += 3
    assert chi2.ppf(0.0005, dof) < total < chi2.ppf(0.9995, dof), (total, dof)


def test_reflections_are_found_and_set_aside():
    cal, truth = _session(20, reflections=0.03)
    sol = cal.solve()
    assert sol.converged and 0.85 < sol.s0 < 1.15
    assert 0.02 * len(cal.obs) < cal.outliers.sum() < 0.05 * len(cal.obs)
    for sid, c in cal.layout.camera_col.items():
        assert np.linalg.norm(sol.x[c : c + 3] - truth[sid][:3]) < 5 * np.sqrt(np.trace(sol.Q[c : c + 3, c : c + 3]))


def test_the_parameter_count_is_the_books():
    assert len(NAMES) == 15 and NAMES[:6] == ("x", "y", "z", "omega", "phi", "kappa")
    cal, _ = _session(3, n_points=10, noise=False)
    assert len(camera_vector(cal.site, "cam-1")) == 15


def test_lvmd_calibrate_runs_the_cameras_method_and_writes_the_lens(tmp_path, capsys):
    import json

    from lvmd.cli.main import main
    from lvmd.site import load_site
    from lvmd.tables import dump_site_toml

    cal, truth = _session(4)
    (tmp_path / "site.toml").write_text(dump_site_toml(cal.site.document))
    (tmp_path / "plan.toml").write_text(dump_site_toml(cal.plan.document))
    (tmp_path / "obs.jsonl").write_text("".join(o.to_json() + "\n" for o, _ in cal.obs))
    rc = main(["calibrate", "--site", str(tmp_path / "site.toml"), "--plan", str(tmp_path / "plan.toml"), "--obs",
               str(tmp_path / "obs.jsonl"), "--site-out", str(tmp_path / "cal.toml"), "--report", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "cameras: " in err and "× 15 parameters" in err
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["method"] == "cameras" and rep["converged"] and rep["global_test"]["passed"]
    out = load_site(tmp_path / "cal.toml")
    for sid, t in truth.items():
        s = out.sensors[sid]
        assert s.pose_cov.shape == (6, 6) and s.calibration == cal.plan.id
        e = s.position - t[:3]
        assert e @ np.linalg.solve(s.pose_cov[:3, :3], e) < 16.27, sid  # χ²(3) at 99.9 %
        got = CameraModel.from_params(s.params["camera"])
        assert abs(got.f[0] - t[6]) < 4 * rep["sensors"][sid]["sigma_internal"]["f"]
        assert abs(got.c[0] - t[7]) < 4 * rep["sensors"][sid]["sigma_internal"]["cu"]
