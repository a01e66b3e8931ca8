"""A calibrated site's pose uncertainty in every fused point (issue 12 item 5; lvmd.fusion.
pose_uncertainty): G against central differences of the measurement functions, and points whose
NEES is χ²(3) when the sensors really are off by their pose_cov (and too large when it is ignored)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import Epoch
from lvmd.fusion.pose_uncertainty import pose_jacobian
from lvmd.geometry import cartesian_to_spherical, rotation, to_local
from lvmd.model import Observation
from lvmd.site import parse_site


def _measure(kind, X, X0, angles):
    d, th, ph = (float(v) for v in cartesian_to_spherical(to_local(rotation(*angles), X0, X)))
    return {"distance": [d], "angles": [th, ph], "hybrid": [d, th, ph]}[kind]


@pytest.mark.parametrize("kind", ["distance", "angles", "hybrid"])
def test_the_pose_jacobian_is_the_derivative_of_the_measurement(kind):
    rng = np.random.default_rng(8)
    h = 1e-7
    for _ in range(20):
        X0, ang = rng.uniform(-2, 2, 3), rng.uniform(-1.2, 1.2, 3)
        X = X0 + rotation(*ang) @ (rng.uniform(0.5, 3, 3) * [1, 1, 1])
        G = pose_jacobian(kind, X, X0, rotation(*ang))
        num = []
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            p, m = np.concatenate([X0, ang]) + e, np.concatenate([X0, ang]) - e
            num.append((np.array(_measure(kind, X, p[:3], p[3:])) - np.array(_measure(kind, X, m[:3], m[3:]))) / (2 * h))
        np.testing.assert_allclose(G, np.stack(num, -1), rtol=1e-5, atol=1e-7)


SENSORS = [("cam-1", "angles", [0.0, 0.0, 3.0], [np.pi, 0.0, 0.0]), ("cam-2", "angles", [5.0, 0.0, 3.0], [np.pi, 0.3, 0.0]),
           ("cam-3", "angles", [0.0, 5.0, 3.0], [np.pi - 0.3, 0.0, 1.0]), ("us-1", "distance", [2.5, 2.5, 3.0], [np.pi, 0, 0]),
           ("us-2", "distance", [4.0, 1.0, 3.0], [np.pi, 0, 0])]
SIG = {"angles": 2e-4, "distance": 1e-3}


def _site(with_cov: bool):
    doc = {"site": {"name": "lab"}, "sensor": []}
    for sid, kind, pos, ang in SENSORS:
        n = 3 if kind == "distance" else 6
        cov = np.diag(([4e-6] * 3 + [1e-6] * 3)[:n])   # 2 mm, 1 mrad
        s = {"id": sid, "kind": kind, "position": pos, "rotation": list(ang),
             "sigma": {"d": SIG[kind]} if kind == "distance" else {"theta": SIG[kind], "phi": SIG[kind]}}
        if with_cov:
            s["pose_cov"] = cov.tolist()
        doc["sensor"].append(s)
    return parse_site(doc, "lab.toml")


def test_points_on_a_calibrated_site_are_honest_about_the_poses():
    """300 runs; in each the true poses are the site's plus an error drawn from pose_cov, the point
    is observed with noise and fused. Mean NEES 3 ± 3√(6/300) = 3 ± 0.42 with the pose uncertainty;
    ignored, the NEES is far above that band."""
    rng = np.random.default_rng(31)
    calibrated, plain = _site(True), _site(False)
    runs = 300
    nees = {"with": [], "without": []}
    for _ in range(runs):
        X = np.array([rng.uniform(1, 4), rng.uniform(1, 4), rng.uniform(0.5, 1.5)])
        obs = []
        for k, (sid, kind, pos, ang) in enumerate(SENSORS):
            cov = calibrated.sensors[sid].pose_cov
            err = rng.multivariate_normal(np.zeros(len(cov)), cov)
            true_pos = np.array(pos) + err[:3]
            true_ang = np.array(ang) + (err[3:] if len(err) == 6 else 0)
            m = np.array(_measure(kind, X, true_pos, true_ang)) + rng.normal(0, SIG[kind], 1 if kind == "distance" else 2)
            vals = {"d": m[0]} if kind == "distance" else {"theta": m[0], "phi": m[1]}
            n = len(m)
            obs.append(Observation("lab", sid, "A", 1, k, kind, vals, np.eye(n) * SIG[kind] ** 2, {}))
        for name, site in (("with", calibrated), ("without", plain)):
            ep = Epoch(group="A", targets=("A",), t_first_ns=1, observations=copy.deepcopy(obs))
            p = fuse_epochs(site, [ep])[0].points[0]
            e = p.x - X
            nees[name].append(float(e @ np.linalg.solve(p.cov, e)))
    band = 3 * np.sqrt(6 / runs)
    assert abs(np.mean(nees["with"]) - 3) < band, np.mean(nees["with"])
    assert np.mean(nees["without"]) > 3 + 5 * band, np.mean(nees["without"])
