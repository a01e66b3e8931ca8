"""Issue 12 item 5 over calibration replications: calibrate a mixed network (a held laser
tracker, 4 cameras, 4 beacons) from 12 stations, then fuse a new point seen by the true sensors on
the calibrated site. The point's NEES, one per replication (independent), has mean 3 if the
calibration's `pose_cov` carries its uncertainty honestly into the point; without it the points
are far too confident."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from lvmd.calibration.network import Network
from lvmd.calibration.output import calibrated_site
from lvmd.calibration.plan import parse_plan
from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import Epoch
from lvmd.site import parse_site
from sims import calsession as calsim

pytestmark = pytest.mark.slow


def test_points_on_calibrated_sites_are_honest_over_calibration_replications():
    rng0 = np.random.default_rng(5)
    sensors = calsim.network(rng0, n_hybrid=1, n_angles=4, n_distance=4)
    est = [s["id"] for s in sensors if s["id"] != "lt-1"]
    seen_by = [s for s in sensors if s["id"] != "lt-1"]  # the tracker alone would make the point
    runs = 150
    nees: dict[str, list[float]] = {"with": [], "without": []}
    for r in range(runs):
        rng = np.random.default_rng(1000 + r)
        obs = calsim.observe(rng, sensors, calsim.stations(rng, 12), samples=1)
        site = parse_site(calsim.site_document(sensors, rng, 0.05, np.radians(2), held=["lt-1"]), "site.toml")
        net = Network(site, parse_plan(calsim.plan_document(est, n_stations=12), "plan.toml"), obs)
        doc = calibrated_site(net, net.solve())
        bare = copy.deepcopy(doc)
        for s in bare["sensor"]:
            s.pop("pose_cov", None)
        X = np.array([rng.uniform(2, 6), rng.uniform(1.5, 4.5), rng.uniform(0.8, 1.6)])
        point = [o for o in calsim.observe(rng, seen_by, [(X - np.array(calsim.BODY["P1"]), np.zeros(3))], samples=1)
                 if o.target == "P1"]
        for o in point:
            o.target = "A"
        for name, d in (("with", doc), ("without", bare)):
            ep = Epoch(group="A", targets=("A",), t_first_ns=point[0].t_ns, observations=copy.deepcopy(point))
            p = fuse_epochs(parse_site(d, "cal.toml"), [ep])[0].points[0]
            e = p.x - X
            nees[name].append(float(e @ np.linalg.solve(p.cov, e)))
    band = 3.29 * np.sqrt(6 / runs)  # the mean of `runs` χ²(3): σ = √(6/runs); 99.9 % two-sided
    assert abs(np.mean(nees["with"]) - 3) < band, np.mean(nees["with"])
    assert np.mean(nees["without"]) > 3 + 5 * band, np.mean(nees["without"])
