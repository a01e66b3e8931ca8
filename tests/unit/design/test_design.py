"""Network design (issue 6, first part): seed 001's Monte Carlo on the fusion's batched GLS,
against the paper's Table A.1; resumable, order-independent runs; requirement selection."""

from __future__ import annotations

import json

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


@pytest.mark.slow  # Table A1's Monte Carlo (12 s)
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
