"""A second start for a station's body pose, for networks of distance sensors (Cricket beacons):
resection in the body frame. Localising each target from the few beacons that hear it, with the
drawing's beacon positions, fails where a target has three or four of them on one ceiling plane
(a mirror twin above the ceiling, a tilt of a radian: measured on book §5.5.4's layouts). The
other way round is better conditioned: each beacon heard by ≥ 3 of the body's targets is
localised in the body frame (book §5.5.2's local solve, lvmd.calibration.layout), and the body
pose is the rigid fit of those local positions onto the beacons' drawing positions. A body whose
targets are coplanar leaves every local solve a mirror twin across its plane; both sides are
fitted and the one the drawing agrees with is kept. The network then keeps, per station, the
start whose distance observations fit best (`distance_cost`)."""

from __future__ import annotations

import numpy as np

from lvmd.calibration import layout
from lvmd.geometry import angles_of, rigid_fit, rotation
from lvmd.model import Observation

#: beacons a resection needs: a rigid fit of 3 points not on a line
MIN_SENSORS = 3


def resection_pose(
    targets: dict[str, np.ndarray], obs: list[Observation], drawing: dict[str, np.ndarray]
) -> np.ndarray | None:
    """(x, y, z, ω, φ, κ) of the body from its distance observations at one station, or None
    when fewer than MIN_SENSORS sensors hear ≥ 3 of its targets (module docstring)."""
    by_sensor: dict[str, dict[str, list[float]]] = {}
    for o in obs:
        if o.kind == "distance" and o.sensor in drawing and o.target in targets:
            by_sensor.setdefault(o.sensor, {}).setdefault(o.target, []).append(float(o.values["d"]))
    P = np.array(list(targets.values()))
    _, s, Vt = np.linalg.svd(P - P.mean(0))
    normal = Vt[2] if len(P) >= 3 else np.array([0.0, 0.0, 1.0])
    sides = (1.0, -1.0) if s[-1] < 1e-6 * max(s[0], 1e-12) else (1.0,)
    best, best_cost = None, np.inf
    for side in sides:
        local, glob = [], []
        for sensor, heard in by_sensor.items():
            if len(heard) < 3:
                continue
            refs = np.array([targets[t] for t in heard])
            d = np.array([float(np.median(v)) for v in heard.values()])
            rows = layout.Rows(np.zeros(len(d), int), 1 + np.arange(len(d)), d, np.full(len(d), 1e-3))
            start = layout.multilaterate(refs, d, side * normal)
            sol = layout.adjust(start[None], rows, fixed=refs, max_iter=30)
            local.append(sol.x.copy())
            glob.append(drawing[sensor])
        if len(local) < MIN_SENSORS:
            return None
        L, G = np.array(local), np.array(glob)
        R, t = rigid_fit(L, G)
        cost = float(np.sum((G - (L @ R.T + t)) ** 2))
        if cost < best_cost:
            best, best_cost = np.concatenate([t, angles_of(R)]), cost
    return best


def distance_cost(
    pose: np.ndarray, targets: dict[str, np.ndarray], obs: list[Observation], drawing: dict[str, np.ndarray]
) -> float:
    """Σ ((d − ‖R p + t − S‖)/σ)² over the station's distance observations, at `pose`."""
    R = rotation(*pose[3:])
    total = 0.0
    for o in obs:
        if o.kind == "distance" and o.sensor in drawing and o.target in targets:
            pred = float(np.linalg.norm(R @ targets[o.target] + pose[:3] - drawing[o.sensor]))
            total += (float(o.values["d"]) - pred) ** 2 / float(o.cov[0, 0])
    return total
