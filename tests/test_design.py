"""Network design (issue 6, first part): seed 001's Monte Carlo on the fusion's batched GLS,
against the paper's Table A.1; resumable, order-independent runs; requirement selection."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from lvmd.design.run import parse_requirements, run_study, select
from lvmd.design.seed001 import Result, cost_per_m2, grid, seed001_preset

#: seed 001 Table A.1 (config: s [m], p_A, c [€/m²], Cvg [%], σ_d [mm]) for the rows tested here
TABLE_A1 = {1: (0.75, 0.225, 195.1, 100.0, 1.18), 13: (1.00, 0.175, 94.3, 100.0, 2.21),
            14: (1.00, 0.150, 86.5, 100.0, 2.46), 33: (1.50, 0.175, 41.9, 97.4, 4.80),
            10: (0.75, 0.0, 71.1, 100.0, 4.64)}


def test_configurations_are_numbered_as_table_a1():
    st = seed001_preset()
    cfg = {k: (s, p) for k, s, p in st.configurations()}
    assert len(cfg) == 140
    for k, (s, p, c, _, _) in TABLE_A1.items():
        assert cfg[k] == pytest.approx((s, p))
        assert cost_per_m2(st, s, p) == pytest.approx(c, abs=0.06)        # eq. 22


def test_the_grid_has_the_density_of_its_spacing():
    st = seed001_preset()
    for s in (0.75, 1.0, 1.5, 2.5, 3.75):
        g = grid(st, s)
        assert len(g) / (15.0 * 15.0) == pytest.approx(1 / s**2, rel=1e-9)
        assert np.all(g[:, 2] == 4.5) and g[:, :2].min() > 0 and g[:, :2].max() < 15.0


def test_sigma_d_matches_table_a1_within_25_percent(tmp_path):
    """The issue's acceptance: σ_d within ±25 % of Table A.1 for rows with Cvg ≥ 95 % (R = 30 here,
    the paper's 200 in docs/validation.md)."""
    st = seed001_preset()
    st.reps = 30
    res = {r.config: r for r in run_study(st, str(tmp_path), only=set(TABLE_A1), progress=open("/dev/null", "w"))}
    for k, (_, _, _, cvg, sigma_d) in TABLE_A1.items():
        assert res[k].sigma_d == pytest.approx(sigma_d, rel=0.25), (k, res[k])
        assert res[k].Cvg >= 95.0
    # more type-A devices, and more devices, give smaller distance errors (seed 001 Figs. 7–8)
    assert res[1].sigma_d < res[13].sigma_d < res[33].sigma_d and res[13].sigma_d < res[14].sigma_d
    assert res[1].sigma_d < res[10].sigma_d


def test_runs_resume_and_do_not_depend_on_order_or_workers(tmp_path):
    st = seed001_preset()
    st.reps, st.points = 4, 40
    devnull = open("/dev/null", "w")
    a = run_study(st, str(tmp_path / "a"), only={33}, workers=1, progress=devnull)
    b = run_study(st, str(tmp_path / "b"), only={32, 33, 34}, workers=2, progress=devnull)
    assert [r for r in b if r.config == 33][0] == a[0]
    first = json.loads((tmp_path / "b" / "configs" / "32.json").read_text())
    log = tmp_path / "log.txt"
    with open(log, "w") as f:
        run_study(st, str(tmp_path / "b"), only={32, 33, 34, 35}, progress=f)
    assert "resuming, 3 of 4" in log.read_text()
    assert json.loads((tmp_path / "b" / "configs" / "32.json").read_text()) == first
    st.reps = 5
    with pytest.raises(ValueError, match="different study"):
        run_study(st, str(tmp_path / "b"), only={32}, progress=devnull)


def test_requirements_select_the_cheapest_configuration():
    def r(k, cost, sigma_d, cvg):
        return Result(k, 1.0, 1.0, 0.1, cost, cvg, cvg, 0.0, sigma_d, 0.0, 0.0, 1, 1)
    rs = [r(1, 100.0, 2.0, 100.0), r(2, 50.0, 4.9, 99.0), r(3, 40.0, 5.2, 99.0), r(4, 30.0, 4.0, 90.0)]
    assert select(rs, parse_requirements("sigma_d<=5,Cvg>=95")).config == 2
    assert select(rs, parse_requirements("sigma_d<=2.5,cost<=100")).config == 1
    assert select(rs, parse_requirements("sigma_d<=1")) is None
    with pytest.raises(ValueError, match="unknown quantity"):
        parse_requirements("sigma<=5")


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


def test_weighting_with_the_pose_uncertainty_is_honest_and_better_than_angles_only():
    """Seed 001 weights by σ_θ alone (eq. 18) although the solver uses calibrated poses with errors
    (eq. 23): its covariance is then far too small. Carrying the pose σ into the angles' covariance
    (issue 6 item 4) makes the covariance honest and σ_d smaller. Bound: 40 independent
    repositionings; points within one share the pose errors, so a repositioning's mean NEES has
    SD ≤ √6 and the mean of 40 an SD ≤ 0.39; 4 SDs = 1.5."""
    from lvmd.design.seed001 import simulate
    out = {}
    for w in ("angles", "pose"):
        st = seed001_preset()
        st.reps, st.weighting = 40, w
        out[w] = simulate(st, 13, 1.0, 0.175, np.random.default_rng([1, 13]))
    assert abs(out["pose"].extra["nees_mean"] - 3.0) < 1.5
    assert out["angles"].extra["nees_mean"] > 10.0
    assert out["pose"].sigma_d < 0.9 * out["angles"].sigma_d


@pytest.mark.parametrize("weighting", ["angles", "pose"])
def test_the_analytic_mode_predicts_the_monte_carlo_sigma_d_within_10_percent(weighting):
    """Issue 6 item 4: σ_d by the law of propagation (no noise drawn) against the Monte Carlo."""
    from lvmd.design.analytic import predict
    from lvmd.design.seed001 import simulate
    for k, s, p in ((13, 1.0, 0.175), (33, 1.5, 0.175), (61, 2.25, 0.225)):
        st = seed001_preset()
        st.weighting, st.reps = weighting, 10
        a = predict(st, k, s, p, np.random.default_rng([2, k]))
        st.reps = 30
        m = simulate(st, k, s, p, np.random.default_rng([3, k]))
        assert a.sigma_d == pytest.approx(m.sigma_d, rel=0.10), (k, a.sigma_d, m.sigma_d)
        assert a.Cvg == pytest.approx(m.Cvg, abs=3.0)


def test_a_designed_layout_runs_live_in_the_simulator(tmp_path):
    """Issue 6 item 6: `lvmd design --site-out` → `lvmd sim --scenario design` → `lvmd run`, separate
    processes over HID report streams and zenoh: the designed network localises the marker."""
    import time
    from pathlib import Path

    from lvmd.bus import Bus, client_settings
    from lvmd.procs import stop_group
    from tests.conftest import free_port, start_lvmd
    spec = Path(__file__).resolve().parent.parent / "docs" / "examples" / "design-6x5.toml"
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


def _kinds_study(shares, weighting="pose"):
    from lvmd.design.seed001 import DeviceType, Study
    cam = DeviceType("B camera", 0.3, 1.1e-3, 0.1, 45.0, 6.0, 40.0)
    us = DeviceType("US beacon", 0.0, 1.0e-3, 0.1, 50.0, 6.0, 20.0, kind="distance", sigma_distance_m=0.003)
    lt = DeviceType("hybrid", 0.001, 1e-4, 0.001, 30.0, 10.0, 5000.0, kind="hybrid", sigma_distance_m=2e-5)
    return Study(area_m=(6.0, 5.0), types=(cam, us, lt), spacings_m=(1.0,), shares=shares, reps=12, points=60,
                 weighting=weighting, seed=4)


def test_any_number_of_types_and_kinds_fuse_cooperatively():
    """Issue 6 item 4: cameras, ultrasound beacons and hybrid instruments in one study, each point
    solved by the cooperative GLS of all that see it. Adding ranging beacons to the cameras lowers
    σ_d; a few hybrid instruments lower it much further; with the pose in the weights the stated
    covariance stays honest for every mix (bound as in the weighting test: 12 repositionings,
    4 SDs of √(6/12) ≈ 2.8)."""
    from lvmd.design.seed001 import simulate
    mixes = {"cameras": (1.0, 0.0, 0.0), "cameras+US": (0.5, 0.5, 0.0), "cameras+US+hybrid": (0.45, 0.45, 0.1)}
    st = _kinds_study(tuple(mixes.values()))
    res = {name: simulate(st, k + 1, 1.0, m, np.random.default_rng([4, k])) for k, (name, m) in enumerate(mixes.items())}
    assert res["cameras+US"].sigma_d < 0.8 * res["cameras"].sigma_d
    assert res["cameras+US+hybrid"].sigma_d < 0.5 * res["cameras+US"].sigma_d
    for r in res.values():
        assert abs(r.extra["nees_mean"] - 3.0) < 2.8, r
        assert r.Cvg > 90
    assert res["cameras+US+hybrid"].cost == pytest.approx(0.45 * 40 + 0.45 * 20 + 0.1 * 5000)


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
