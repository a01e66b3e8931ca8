"""Calibration throughput (issue 12: 20 sensors × 500 stations in ≤ 10 s here): lvmd's sparse
adjustment (lvmd.calibration) against scipy.optimize.least_squares (trf, sparse Jacobian, lsmr)
on the same problem, in the same run; then the large case alone.

    python benchmarks/calibration.py [--stations 500] [--sensors 20]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from lvmd.calibration.network import Network  # noqa: E402
from lvmd.calibration.plan import parse_plan  # noqa: E402
from lvmd.site import parse_site  # noqa: E402
from sims import calsession  # noqa: E402


def session(n_sensors: int, n_stations: int, seed: int = 5):
    rng = np.random.default_rng(seed)
    n_ang = (n_sensors - 1) // 2
    sensors = calsession.network(rng, n_hybrid=1, n_angles=n_ang, n_distance=n_sensors - 1 - n_ang)
    poses = calsession.stations(rng, n_stations)
    obs = calsession.observe(rng, sensors, poses, samples=1)
    site = parse_site(calsession.site_document(sensors, rng, 0.05, np.radians(2), held=["lt-1"]), "bench.toml")
    plan = parse_plan(calsession.plan_document([s["id"] for s in sensors[1:]], n_stations=n_stations), "bench.toml")
    return site, plan, obs


def lvmd_time(site, plan, obs):
    t = time.perf_counter()
    net = Network(site, plan, obs)
    sol = net.solve()
    return time.perf_counter() - t, sol, net


def scipy_time(site, plan, obs):
    t = time.perf_counter()
    net = Network(site, plan, obs)
    x0 = net.problem().x0

    def fun(x):
        return -net.linearize(x).e  # least_squares minimises ‖f‖²: f = predicted − observed, whitened

    def jac(x):
        return net.linearize(x).A

    res = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", x_scale="jac", xtol=1e-12, ftol=1e-12)
    return time.perf_counter() - t, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stations", type=int, default=500)
    ap.add_argument("--sensors", type=int, default=20)
    args = ap.parse_args()
    print(f"{'sensors':>7} {'stations':>8} {'obs':>7} {'unknowns':>8} {'lvmd s':>7} {'scipy s':>8} {'ratio':>6} {'χ² lvmd':>9} {'χ² scipy':>9}")
    for n_s, n_st in ((args.sensors, 50), (args.sensors, 100)):
        site, plan, obs = session(n_s, n_st)
        t_l, sol, net = lvmd_time(site, plan, obs)
        t_s, res = scipy_time(site, plan, obs)
        print(f"{n_s:7d} {n_st:8d} {len(obs):7d} {net.layout.size:8d} {t_l:7.2f} {t_s:8.2f} {t_s / t_l:6.1f} "
              f"{sol.chi2:9.1f} {2 * res.cost:9.1f}")
    site, plan, obs = session(args.sensors, args.stations)
    t_l, sol, net = lvmd_time(site, plan, obs)
    print(f"{args.sensors:7d} {args.stations:8d} {len(obs):7d} {net.layout.size:8d} {t_l:7.2f} {'-':>8} {'-':>6} "
          f"{sol.chi2:9.1f} {'-':>9}   (goal ≤ 10 s; {sol.iterations} iterations, s0 = {sol.s0:.3f})")


if __name__ == "__main__":
    main()
