"""Base stations from a capture (issue 31 item 4): the plan and the start that `lvmd calibrate
--usbmon` gives the `network` method, where other calibrations read them from a plan file and a
site drawing.

- Stations: the intervals in which the tracked device is still, found from its angles: a
  revolution is still when the median over its photodiodes of max(|Δθ|/σθ, |Δφ|/σφ) against the
  same photodiode's previous revolution (≤ 50 ms before) is below `STILL_Z`; runs of still
  revolutions lasting `MIN_STILL_S` or more, less `TRIM_S` at each end, are stations. The
  device is the one with the most observations; each station's body is that device's body.
- Datum: the first station's body frame (that station's pose is held), levelled when the body has
  an inclinometer (a Lighthouse receiver's accelerometer): then the global z is up, turned from
  the body's z by the least rotation that takes the body's median "up" there, so the tilt rows of
  every station hold. The base stations' poses are estimated in it.
- Start: each base station's pose by resection of the photodiodes it sees at the first station in
  which it sees 4 or more (their median directions), by orthogonal iteration (Lu, Hager and
  Mjolsness 2000: alternate a rigid fit of the body's points to points on the measured rays and
  the projection of the fitted points on the rays), started at the distance the rays' spread
  implies.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import replace

import numpy as np

from lvmd.calibration.plan import Body, Plan, Station
from lvmd.calibration.stations import CalibrationError
from lvmd.geometry import angles_of, rigid_fit, rotation, spherical_to_cartesian
from lvmd.model import Observation
from lvmd.site import Site

STILL_Z = 4.0
MIN_STILL_S = 1.0
TRIM_S = 0.2
MIN_RAYS = 4
GOOD_START_RAD = 5e-4  # rms of a resection good enough to start from (the jitter is ~2e-5, the model's ~1e-4)


def still_intervals(observations: list[Observation], body_targets: set[str]) -> list[tuple[int, int]]:
    """[(t_start_ns, t_end_ns)] in which the body is still (module docstring)."""
    last: dict[tuple[str, str], tuple[int, np.ndarray]] = {}
    per_rev: dict[int, list[float]] = defaultdict(list)
    for o in observations:
        if o.target not in body_targets or o.kind != "angles":
            continue
        key, v = (o.sensor, o.target), o.vector()
        prev = last.get(key)
        if prev is not None and 0 < o.t_ns - prev[0] <= 50_000_000:
            z = float(np.max(np.abs(v - prev[1]) / np.sqrt(np.diag(o.cov))))
            per_rev[o.t_ns // 20_000_000].append(z)
        last[key] = (o.t_ns, v)
    verdict = {slot: float(np.median(z)) < STILL_Z for slot, z in per_rev.items()}
    still = sorted(s for s, v in verdict.items() if v)
    moving = {s for s, v in verdict.items() if not v}
    runs: list[list[int]] = []
    for slot in still:  # a run bridges up to two slots without a verdict (no photodiode seen twice)
        if runs and slot - runs[-1][1] <= 3 and not any(runs[-1][1] < m < slot for m in moving):
            runs[-1][1] = slot
        else:
            runs.append([slot, slot])
    out = []
    for a, b in runs:
        t0, t1 = a * 20_000_000 + int(TRIM_S * 1e9), (b + 1) * 20_000_000 - int(TRIM_S * 1e9)
        if t1 - t0 >= (MIN_STILL_S - 2 * TRIM_S) * 1e9:
            out.append((t0, t1))
    return out


def plan_from_capture(site: Site, observations: list[Observation], source: str) -> Plan:
    """The `network` plan of a capture (module docstring)."""
    counts: dict[str, int] = defaultdict(int)
    owner = {t: b.id for b in site.bodies.values() for t in b.targets}
    for o in observations:
        if o.target in owner:
            counts[owner[o.target]] += 1
    if not counts:
        raise CalibrationError(f"{source}: no observation of a device's photodiode: nothing to calibrate from")
    body = site.bodies[max(counts, key=lambda b: counts[b])]
    intervals = still_intervals(observations, set(body.targets))
    if not intervals:
        raise CalibrationError(
            f"{source}: {body.id} is never still for {MIN_STILL_S:g} s: no station to calibrate from"
        )
    datum = _levelled(body, observations, intervals[0])
    stations = [
        Station(f"still-{k + 1}", body.id, t0, t1, datum if k == 0 else None) for k, (t0, t1) in enumerate(intervals)
    ]
    estimate = sorted(s for s, cfg in site.sensors.items() if "lighthouse" in cfg.params)
    doc = {"calibration": {"method": "network", "datum": "fixed", "estimate": estimate}}
    bodies = {body.id: Body(body.id, dict(body.targets), 0.0, body.tilt, body.tilt_rotation)}
    return Plan("network", estimate, "fixed", bodies, stations, source, "lighthouse-capture", doc)


def _levelled(body, observations: list[Observation], window: tuple[int, int]) -> np.ndarray:
    """The datum pose (module docstring): zero, or the least rotation levelling the body."""
    rp = [o.vector() for o in observations if o.sensor == body.tilt and window[0] <= o.t_ns <= window[1]]
    if body.tilt is None or not rp:
        return np.zeros(6)
    roll, pitch = np.median(np.array(rp), axis=0)
    u_sensor = np.array([-np.sin(pitch), np.cos(pitch) * np.sin(roll), np.cos(pitch) * np.cos(roll)])
    up = rotation(*body.tilt_rotation) @ u_sensor  # the body's "up", body frame
    axis = np.cross(up, [0.0, 0.0, 1.0])
    s, c = np.linalg.norm(axis), float(up[2])
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = axis / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + s * K + (1 - c) * K @ K
    return np.concatenate([np.zeros(3), angles_of(R)])


def resect(points: np.ndarray, rays: np.ndarray, starts: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """R, t with rays ∝ R·points + t (rays unit, (N, 3)): least squares of the rays' (θ, φ) from
    `starts` orientations (a fixed seed; the first the orthogonal iteration's, module docstring),
    each placed at the distance the rays' spread implies; the first fit within GOOD_START_RAD rms, or
    the best. A small body seen
    from metres has shallow local minima that one start does not escape (on the LH2 capture the
    orthogonal iteration alone stopped at 2.6 mrad rms where the best fit is 0.13 mrad)."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    n = len(points)
    i, j = np.triu_indices(n, 1)
    spread = np.linalg.norm(points[i] - points[j], axis=1) / np.maximum(
        np.linalg.norm(rays[i] - rays[j], axis=1), 1e-12
    )
    depth = float(np.median(spread))
    tp = np.stack([np.arctan2(rays[:, 1], rays[:, 0]), np.arcsin(np.clip(rays[:, 2], -1, 1))], -1)

    def residual(x: np.ndarray) -> np.ndarray:
        q = points @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:]
        th = np.arctan2(q[:, 1], q[:, 0])
        ph = np.arcsin(q[:, 2] / np.linalg.norm(q, axis=1))
        return np.concatenate([np.angle(np.exp(1j * (th - tp[:, 0]))), ph - tp[:, 1]])

    R0, _ = _orthogonal_iteration(points, rays, depth)
    centre, mean_ray = points.mean(axis=0), rays.mean(axis=0) / np.linalg.norm(rays.mean(axis=0))
    orientations = [R0, *Rotation.random(starts - 1, random_state=31).as_matrix()]
    best = None
    for R in orientations:
        x0 = np.concatenate([Rotation.from_matrix(R).as_rotvec(), depth * mean_ray - R @ centre])
        fit = least_squares(residual, x0, x_scale="jac")
        if best is None or fit.cost < best.cost:
            best = fit
        if np.sqrt(2 * best.cost / len(best.fun)) < GOOD_START_RAD:
            break  # a start the network refines; the rest would only find the same minimum
    assert best is not None
    return Rotation.from_rotvec(best.x[:3]).as_matrix(), best.x[3:]


def _orthogonal_iteration(points: np.ndarray, rays: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Lu, Hager and Mjolsness (2000): rigid fits to points on the rays, then their depths."""
    d = np.full(len(points), depth)
    R, t = rigid_fit(points, rays * d[:, None])
    for _ in range(200):
        d = np.maximum(np.einsum("ij,ij->i", points @ R.T + t, rays), 1e-6)
        R, t = rigid_fit(points, rays * d[:, None])
    return R, t


def start_site(site: Site, plan: Plan, observations: list[Observation]) -> Site:
    """The site with each estimated base station at its resected pose (module docstring)."""
    body = plan.bodies[plan.stations[0].body]
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for st in plan.stations:
        if st.pose is None:
            continue  # only stations whose body pose is known can start a resection
        rays: dict[str, dict[str, list[np.ndarray]]] = defaultdict(lambda: defaultdict(list))
        for o in observations:
            if st.t_start_ns <= o.t_ns <= st.t_end_ns and o.kind == "angles" and o.target in body.targets:
                rays[o.sensor][o.target].append(o.vector())
        for sid, per_target in rays.items():
            if sid in poses or sid not in plan.estimate or len(per_target) < MIN_RAYS:
                continue
            labels = sorted(per_target)
            tp = np.array([np.median(per_target[k], axis=0) for k in labels])
            u = spherical_to_cartesian(np.ones(len(tp)), tp[:, 0], tp[:, 1])
            R, t = resect(np.array([body.targets[k] for k in labels]), u)
            Rb, tb = rotation(*st.pose[3:]), st.pose[:3]  # the body in the global frame
            poses[sid] = (Rb @ R.T, Rb @ (-R.T @ t) + tb)  # the station's frame: X = R x + X0
    missing = [s for s in plan.estimate if s not in poses]
    if missing:
        raise CalibrationError(
            f"{', '.join(missing)}: seen by fewer than {MIN_RAYS} photodiodes at the first still station: "
            "no start for its pose"
        )
    sensors = dict(site.sensors)
    for sid, (R, X0) in poses.items():
        sensors[sid] = replace(sensors[sid], position=X0, rotation_angles=angles_of(R))
    return replace(site, sensors=sensors)
