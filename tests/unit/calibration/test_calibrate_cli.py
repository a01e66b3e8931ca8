"""`lvmd calibrate` (issue 12): site + plan + observations in, a calibrated site file (pose,
pose_cov, calibration) and a report out; the calibrated site loads and its poses are the truth
within their own covariance."""

from __future__ import annotations

import json

import numpy as np

from lvmd.cli.main import main
from lvmd.site import load_site
from lvmd.tables import dump_site_toml
from sims import calsession as calsim


def _calibrate(d, *args: str) -> int:
    """`lvmd calibrate` on d's site.toml, plan.toml and obs.jsonl, with `args`."""
    return main(["calibrate", "--site", str(d / "site.toml"), "--plan", str(d / "plan.toml"), "--obs",
                 str(d / "obs.jsonl"), *args])


def test_calibrate_writes_a_calibrated_site_and_its_report(tmp_path, capsys):
    rng = np.random.default_rng(21)
    sensors = calsim.network(rng)
    poses = calsim.stations(rng, 10)
    obs = calsim.observe(rng, sensors, poses, samples=2)
    (tmp_path / "site.toml").write_text(
        dump_site_toml(calsim.site_document(sensors, rng, 0.05, np.radians(2), held=["lt-1"]))
    )
    (tmp_path / "plan.toml").write_text(dump_site_toml(calsim.plan_document(["cam-*", "us-*"], n_stations=10)))
    (tmp_path / "obs.jsonl").write_text("".join(o.to_json() + "\n" for o in obs) + "not json\n")
    rc = _calibrate(tmp_path, "--site-out", str(tmp_path / "cal.toml"), "--report", str(tmp_path / "report.json"))
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "converged" in err and "line " in err  # the bad line is named, not fatal
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["method"] == "network" and rep["datum"] == "fixed" and rep["converged"]
    assert rep["bad_lines"] == 1 and rep["held_sensors"] == ["lt-1"]
    assert rep["guidance"]["missing"] == [] and rep["guidance"]["determined_after_station"] is not None
    assert 0.8 < rep["s0"] < 1.2 and rep["global_test"]["passed"]
    assert len(rep["observations"]) == len(obs) and rep["outliers"] <= 0.005 * len(obs) * 3 + 1
    cal = load_site(tmp_path / "cal.toml")
    for s in sensors:
        cfg = cal.sensors[s["id"]]
        if s["id"] == "lt-1":
            assert cfg.pose_cov is None and cfg.calibration is None
            continue
        assert cfg.calibration == "calibration"
        k = 3 if s["kind"] == "distance" else 6
        assert cfg.pose_cov.shape == (k, k)
        e = cfg.position - s["position"]
        # the position error against its own covariance: χ²(3) < 16.3 (p = 0.001)
        assert e @ np.linalg.solve(cfg.pose_cov[:3, :3], e) < 16.3, s["id"]
        assert rep["sensors"][s["id"]]["m_per_dof"] >= 2


def test_calibrate_runs_every_mscms1_procedure_on_the_same_observations(tmp_path, capsys):
    """Book §5.5.4's protocol: one recorded session, fed to the three procedures (--method)."""
    from tests.support.mscms1_sessions import session

    s = session(8, seed=11)
    (tmp_path / "site.toml").write_text(dump_site_toml(s.site.document))
    (tmp_path / "plan.toml").write_text(dump_site_toml(s.plan.document))
    (tmp_path / "obs.jsonl").write_text("".join(o.to_json() + "\n" for o in s.observations))
    for method in ("mscms1-anchored", "mscms1-free", "mscms1-planar"):
        out = tmp_path / f"{method}.toml"
        rc = _calibrate(tmp_path, "--method", method, "--site-out", str(out), "--report", str(tmp_path / f"{method}.json"))
        err = capsys.readouterr().err
        rep = json.loads((tmp_path / f"{method}.json").read_text())
        assert rep["method"] == method and rep["rejected"] == {}, err
        assert rc == (0 if rep["converged"] else 1), err
        assert f"{method}: " in err and "(node, station, device) means" in err
        assert len(rep["sensors"]) == 8 and rep["timing"]["stations"] == 7
        assert all(
            o["kind"] in ("mean_distance", "internode_distance", "internode_distance_2d") for o in rep["observations"]
        )
        cal = load_site(out)
        for sid, cfg in cal.sensors.items():
            assert cfg.calibration == s.plan.id and cfg.pose_cov.shape == (3, 3)
            if method == "mscms1-anchored":  # the stations' frame: against the truth directly
                e = cfg.position - s.truth[sid]
                assert e @ np.linalg.solve(cfg.pose_cov, e) < 16.3, (sid, e)
        if method == "mscms1-planar":
            assert set(rep["diagnostics"]["local_z_spread_m"]) == set(s.truth)
