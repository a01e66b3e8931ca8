"""The calibration's convergence basin (issue 12 "measure"): the fraction of sessions that
converge to the truth when the site file's poses are off by up to ±0.1/0.3/0.5 m and ±3/10/30°
(uniform), for the `network` method on sims.calsession's mixed network (a tracker held, 4 cameras,
4 ultrasound beacons, 12 stations of a 4-target probe).

    python scripts/calibration_basin.py [--runs 20]
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from lvmd.calibration.network import Network  # noqa: E402
from lvmd.calibration.stations import CalibrationError  # noqa: E402
from lvmd.calibration.plan import parse_plan  # noqa: E402
from lvmd.site import parse_site  # noqa: E402
from sims import calsession  # noqa: E402


def run(rng, dm: float, da_deg: float) -> bool:
    sensors = calsession.network(rng)
    poses = calsession.stations(rng, 12)
    obs = calsession.observe(rng, sensors, poses, samples=2)
    site = parse_site(calsession.site_document(sensors, rng, dm, np.radians(da_deg), held=["lt-1"]), "b.toml")
    plan = parse_plan(calsession.plan_document([s["id"] for s in sensors[1:]]), "b.toml")
    try:
        net = Network(site, plan, obs)
        sol = net.solve()
    except (CalibrationError, np.linalg.LinAlgError, RuntimeError):
        return False
    sens, _, _ = net.unpack(sol.x)
    err = max(np.linalg.norm(sens[s["id"]][0] - s["position"]) for s in sensors)
    return bool(sol.converged and sol.global_test()["passed"] and err < 0.01)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    args = ap.parse_args()
    rng = np.random.default_rng(2026)
    print(f"{'start error':>14} " + " ".join(f"{a:>6g}°" for a in (3, 10, 30)))
    for dm in (0.1, 0.3, 0.5):
        row = [sum(run(rng, dm, da) for _ in range(args.runs)) / args.runs for da in (3, 10, 30)]
        print(f"{'±' + format(dm, 'g') + ' m':>14} " + " ".join(f"{100 * f:6.0f}%" for f in row))


if __name__ == "__main__":
    main()
