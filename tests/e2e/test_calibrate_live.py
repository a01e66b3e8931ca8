"""`lvmd calibrate --live` (issue 12's user story): observations of a running site taken from the
bus (zenoh on a free loopback port) while the stations' windows pass; the operator is told each
station's state and the re-solve after it; the calibrated site and report are written at the end."""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from lvmd.bus import Bus
from lvmd.cli.main import main
from lvmd.procs import free_port
from lvmd.site import ZenohSettings, load_site, parse_site
from lvmd.tables import dump_site_toml
from sims import calsession


def test_live_calibration_guides_the_operator_and_writes_the_site(tmp_path, capsys):
    rng = np.random.default_rng(41)
    sensors = calsession.network(rng)
    n = 4
    poses = calsession.stations(rng, n)
    window = 700_000_000  # 0.7 s stations, 0.7 s apart
    start = time.time_ns() + 1_500_000_000
    obs = calsession.observe(rng, sensors, poses, samples=2, window_ns=window)
    shift = start - calsession.T0
    for o in obs:
        o.t_ns += shift
    ep = f"tcp/127.0.0.1:{free_port()}"
    site_doc = calsession.site_document(sensors, rng, 0.05, np.radians(2), held=["lt-1"])
    site_doc["zenoh"] = {"mode": "peer", "listen": [ep], "connect": []}
    (tmp_path / "site.toml").write_text(dump_site_toml(site_doc))
    plan = calsession.plan_document([s["id"] for s in sensors[1:]], n_stations=n, window_ns=window)
    for st in plan["calibration"]["station"]:
        st["t_start_ns"] += shift
        st["t_end_ns"] += shift
    (tmp_path / "plan.toml").write_text(dump_site_toml(plan))
    site = parse_site(site_doc, "site.toml")
    publisher = Bus(site.name, ZenohSettings(mode="peer", listen=[ep], connect=[]))
    progress: list[dict] = []  # lvm.calibprogress/1, as `lvmd view` gets it
    publisher.subscribe(publisher.keys.calibration, lambda k, p: progress.append(json.loads(p)))

    def publish():
        time.sleep(1.0)  # the calibration's subscriber is up by then
        for o in sorted(obs, key=lambda o: o.t_ns):
            wait = (o.t_ns - time.time_ns()) / 1e9
            if wait > 0:
                time.sleep(wait)
            publisher.put(publisher.keys.obs(o.sensor), o.to_json())

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        rc = main(["calibrate", "--live", "--site", str(tmp_path / "site.toml"), "--plan", str(tmp_path / "plan.toml"),
                   "--connect", ep, "--site-out", str(tmp_path / "cal.toml"), "--report", str(tmp_path / "r.json"),
                   "--duration", "20"])
    finally:
        th.join(5)
        publisher.close()
    err = capsys.readouterr().err
    assert rc == 0, err
    for k in range(1, n + 1):
        assert f"captured s{k}:" in err, err
    assert "hold the probe still" in err and "re-solved on" in err
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["converged"] and len(rep["observations"]) == len(obs)
    assert progress and {p["schema"] for p in progress} == {"lvm.calibprogress/1"}
    done = [p["stations_done"] for p in progress]
    assert done == sorted(done) and done[-1] == n and all(p["stations_total"] == n for p in progress)
    assert set(progress[-1]["m_per_dof"]) == {s["id"] for s in sensors[1:]}  # the sensors to estimate
    assert any(p["current"] is not None and p["current"]["seconds_left"] > 0 for p in progress)
    assert isinstance(progress[-1]["s0"], float) and progress[-1]["s0"] > 0  # the live re-solve's
    for a, b in zip(progress, progress[1:], strict=False):
        assert all(b["m_per_dof"][s] >= a["m_per_dof"][s] for s in a["m_per_dof"])  # counts only grow
    cal = load_site(tmp_path / "cal.toml")
    for s in sensors[1:]:
        e = cal.sensors[s["id"]].position - s["position"]
        assert e @ np.linalg.solve(cal.sensors[s["id"]].pose_cov[:3, :3], e) < 16.3, s["id"]
