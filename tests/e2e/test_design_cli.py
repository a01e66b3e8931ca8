"""Network design from the command line (`lvmd design`, `lvmd sim --scenario design`): seed 001's Monte Carlo on the fusion's batched GLS,
against the paper's Table A.1; resumable, order-independent runs; requirement selection."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from tests.support import ROOT


def test_cli_writes_results_and_selects(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lvmd.cli", "design", "--preset", "seed001", "--out", str(tmp_path),
                        "--only", "33,34", "--reps", "3", "--points", "40", "--require", "sigma_d<=20,Cvg>=90"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    head = (tmp_path / "results.csv").read_text().splitlines()[0]
    assert head == "config,delta,s,pA,cost,Cvg,mu_d,sigma_d,mu_P,sigma_P"
    assert "cheapest configuration" in r.stdout and "no. 34" in r.stdout     # 34 is cheaper than 33
    assert json.loads((tmp_path / "results.json").read_text())["results"][0]["config"] == 33
    bad = subprocess.run([sys.executable, "-m", "lvmd.cli", "design", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "exactly one of --spec" in bad.stderr


def test_a_designed_layout_runs_live_in_the_simulator(tmp_path):
    """Issue 6 item 6: `lvmd design --site-out` → `lvmd sim --scenario design` → `lvmd run`, separate
    processes over HID report streams and zenoh: the designed network localises the marker."""
    import time

    from lvmd.bus import Bus, client_settings
    from lvmd.procs import stop_group
    from tests.support.procs import free_port, start_lvmd
    spec = ROOT / "docs" / "examples" / "design-6x5.toml"
    site = tmp_path / "site.toml"
    r = subprocess.run([sys.executable, "-m", "lvmd.cli", "design", "--spec", str(spec), "--out", str(tmp_path / "d"),
                        "--only", "10", "--reps", "3", "--points", "40", "--no-plots", "--site-out", str(site)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and site.exists(), r.stderr
    ep = f"tcp/127.0.0.1:{free_port()}"
    live = tmp_path / "live.toml"
    sim = start_lvmd("sim", "--scenario", "design", "--site-in", str(site), "--site-out", str(live),
                     "--dir", str(tmp_path), "--zenoh", ep)
    run = None
    points, truth = [], []
    try:
        t_end = time.monotonic() + 20
        while not live.exists():
            assert sim.poll() is None and time.monotonic() < t_end
            time.sleep(0.1)
        run = start_lvmd("run", "--site", str(live))
        time.sleep(2.0)
        bus = Bus("design", client_settings(ep))
        subs = [bus.subscribe(bus.keys.point("A"), lambda k, p: points.append(json.loads(p))),
                bus.subscribe(bus.keys.truth("A"), lambda k, p: truth.append(json.loads(p)))]
        time.sleep(6.0)
        for s in subs:
            s.undeclare()
        bus.close()
    finally:
        if run is not None:
            stop_group(run)
        stop_group(sim)
    ok = [p for p in points if p["verdict"] == "accepted" and p["x"] is not None]
    assert len(ok) >= 20 and truth, (len(points), len(truth))
    tt = np.array([t["t_ns"] for t in truth])
    err = [np.linalg.norm(np.array(p["x"]) - np.array(truth[int(np.argmin(np.abs(tt - p["t_ns"])))]["x"]))
           for p in ok]
    assert np.median(err) < 0.02          # metres: ≈ 50 mm/s marker, truth at 10 Hz, σ of a few mm


def test_a_spec_with_three_kinds_runs_from_the_cli(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text("""
[study]
area_m = [6.0, 5.0]
spacings_m = [1.0, 1.5]
shares = [[1.0, 0.0], [0.5, 0.5]]
reps = 3
points = 40
[[type]]
name = "camera"
sigma_angle_deg = 0.3
sigma_location_m = 0.0011
sigma_orientation_deg = 0.1
phi_min_deg = 45.0
d_max_m = 6.0
cost = 40.0
[[type]]
name = "US beacon"
kind = "distance"
sigma_distance_m = 0.003
sigma_angle_deg = 0.0
sigma_location_m = 0.001
sigma_orientation_deg = 0.1
phi_min_deg = 50.0
d_max_m = 6.0
cost = 20.0
""")
    r = subprocess.run([sys.executable, "-m", "lvmd.cli", "design", "--spec", str(spec), "--out", str(tmp_path / "o"),
                        "--no-plots"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    rows = (tmp_path / "o" / "results.csv").read_text().splitlines()
    assert len(rows) == 5
    spec.write_text(spec.read_text().replace('kind = "distance"', 'kind = "sonar"'))
    bad = subprocess.run([sys.executable, "-m", "lvmd.cli", "design", "--spec", str(spec), "--out", str(tmp_path / "p")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "kind must be angles, distance or hybrid" in bad.stderr


def test_plots_are_drawn_for_a_grid_of_configurations(tmp_path):
    r = subprocess.run([sys.executable, "-m", "lvmd.cli", "design", "--preset", "seed001", "--out", str(tmp_path),
                        "--only", "121,122,131,132", "--reps", "2", "--points", "30", "--require", "Cvg>=10"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    for name in ("sigma_d.png", "sigma_d.svg", "cost.png", "cost.svg"):
        data = (tmp_path / name).read_bytes()
        assert len(data) > 5000 and (data[:4] == b"\x89PNG" or b"<svg" in data[:400])
    one = subprocess.run([sys.executable, "-m", "lvmd.cli", "design", "--preset", "seed001", "--out",
                          str(tmp_path / "one"), "--only", "33", "--reps", "2", "--points", "30"],
                         capture_output=True, text=True, timeout=120)
    assert one.returncode == 0 and "no plots: plots need at least two density" in one.stderr
