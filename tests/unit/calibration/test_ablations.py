"""Seed 003 §6.5 test 8, the authors' own factors, as ablations of `network`: the number of
acquisitions, the artefact (calibrated lengths between stations) on and off, and the probe's
calibration σ. The predicted uncertainty (the sensors' position covariance) must shrink with
more acquisitions and with the artefact and grow with a worse probe calibration, and the Monte
Carlo spread must follow the prediction: per run the summed position NEES of the estimated
sensors has mean 3n, tested against its own standard error (t-test, 99.9 %)."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.calibration.network import Network
from lvmd.calibration.plan import parse_plan
from lvmd.site import parse_site
from sims import calsession as calsim

pytestmark = pytest.mark.slow
RUNS = 40
T_999 = 3.56  # Student t, 39 dof, two-sided 99.9 %
#: cameras only, cam-1 held: the scale then comes from the probe's calibrated geometry and the
#: artefact alone — the factors under test (a tracker or beacons would fix it themselves)
HELD = "cam-1"
PROBE_SIGMA = 1e-5  # the baseline probe calibration (CMM), m


def _config(n_stations: int, artefact: bool, probe_sigma: float):
    """(predicted mean σ² of the sensors' positions, NEES per run) over RUNS noisy sessions."""
    rng = np.random.default_rng(77)
    sensors = calsim.network(rng, n_hybrid=0, n_angles=6, n_distance=0)
    poses = calsim.stations(rng, n_stations)
    # a plate's seats: station 2k+1's tip 0.4 m from station 2k's (in every configuration, so that
    # the artefact's is the same geometry; only with `artefact` is the length known, to 10 µm)
    for k in range(0, n_stations - 1, 2):
        poses[k + 1] = (poses[k][0] + np.array([0.4, 0.0, 0.0]), poses[k + 1][1])
    # the body as the probe's calibration gave it: its true coordinates off by probe_sigma
    true_body = {k: np.array(v) for k, v in calsim.BODY.items()}
    site = parse_site(calsim.site_document(sensors, rng, 0.05, np.radians(2), held=[HELD]), "site.toml")
    est = [s["id"] for s in sensors if s["id"] != HELD]
    predicted, nees = [], []
    for _ in range(RUNS):
        doc = calsim.plan_document(est, n_stations=n_stations, sigma=probe_sigma)
        calibrated = {k: v + rng.normal(0, probe_sigma, 3) for k, v in true_body.items()}  # once per run
        doc["calibration"]["body"][0]["targets"] = {k: [float(x) for x in v] for k, v in calibrated.items()}
        if artefact:
            doc["calibration"]["length"] = [
                {"a": f"s{k + 1}", "b": f"s{k + 2}", "d": 0.4, "sigma": 1e-5} for k in range(0, n_stations - 1, 2)
            ]
        net = Network(site, parse_plan(doc, "plan.toml"), calsim.observe(rng, sensors, poses, samples=1))
        sol = net.solve()
        assert sol.converged
        total, var = 0.0, 0.0
        for s in sensors:
            if s["id"] == HELD:
                continue
            c = net.layout.sensor_col[s["id"]]
            Q = sol.Q[c : c + 3, c : c + 3]
            e = sol.x[c : c + 3] - s["position"]
            total += float(e @ np.linalg.solve(Q, e))
            var += float(np.trace(Q))
        predicted.append(var / len(est))
        nees.append(total)
    return float(np.mean(predicted)), np.array(nees), 3 * len(est)


def _consistent(nees: np.ndarray, expected: float) -> bool:
    return abs(nees.mean() - expected) < T_999 * nees.std(ddof=1) / np.sqrt(len(nees))


def test_more_acquisitions_the_artefact_and_a_better_probe_each_shrink_the_uncertainty_honestly():
    """(Measured figures in the session note / docs/calibration.md.)"""
    pred = {}
    for name, args in {
        "6 stations": (6, False, PROBE_SIGMA),
        "12 stations": (12, False, PROBE_SIGMA),
        "24 stations": (24, False, PROBE_SIGMA),
        "12 + artefact": (12, True, PROBE_SIGMA),
        "12, probe σ 100 µm": (12, False, 1e-4),
    }.items():
        p, nees, k = _config(*args)
        assert _consistent(nees, k), (name, nees.mean(), k)
        pred[name] = p
    assert pred["24 stations"] < pred["12 stations"] < pred["6 stations"], pred
    assert pred["12 + artefact"] < pred["12 stations"], pred
    assert pred["12, probe σ 100 µm"] > pred["12 stations"], pred
