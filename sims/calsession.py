"""A simulated calibration session, straight into observations: a mixed network (hybrid trackers,
cameras, rotary lasers, distance beacons), a rigid multi-target body moved through stations, and
each sensor's noisy view of each visible target (the forward model, DESIGN.md §4; noise from each
observation's own covariance). For lvmd.calibration's tests and benchmarks/calibration.py, not
through drivers."""

from __future__ import annotations

import numpy as np

from lvmd.geometry import cartesian_to_spherical, rotation, to_local
from lvmd.model import Observation

T0 = 1_800_000_000_000_000_000
BODY = {"P1": [0.0, 0.0, 0.25], "P2": [0.12, 0.0, 0.30], "P3": [0.0, 0.10, 0.35], "P4": [-0.08, -0.06, 0.28]}
SIGMA = {"distance": 1e-3, "angles": 2e-4, "hybrid_d": 2e-5, "hybrid_a": 5e-6}


def network(rng, n_hybrid=1, n_angles=4, n_distance=4):
    """Sensor dicts: id, kind, position, angles (their truth), around a 10 × 8 m room."""
    out = []
    for i in range(n_hybrid):
        out.append(
            {
                "id": f"lt-{i + 1}",
                "kind": "hybrid",
                "position": np.array([-2.0 - i, 1.0 + 3 * i, 1.4]),
                "angles": np.array([0.02, -0.01, rng.uniform(-1, 1)]),
            }
        )
    for i in range(n_angles):
        a = 2 * np.pi * i / n_angles
        C = np.array([4 + 5 * np.cos(a), 3 + 4 * np.sin(a), 2.8])
        # look at the room's middle: ω = π (down) then tilt toward the centre
        out.append(
            {
                "id": f"cam-{i + 1}",
                "kind": "angles",
                "position": C,
                "angles": np.array([np.pi - 0.5 * np.sin(a), -0.5 * np.cos(a), rng.uniform(-np.pi, np.pi)]),
            }
        )
    for i in range(n_distance):
        out.append(
            {
                "id": f"us-{i + 1}",
                "kind": "distance",
                "position": np.array([rng.uniform(1, 7), rng.uniform(1, 5), 3.0]),
                "angles": np.array([np.pi, 0, 0]),
            }
        )
    return out


def site_document(sensors, rng=None, perturb_m=0.0, perturb_rad=0.0, held=(), tilt=False):
    """A site document with these sensors' poses, perturbed like an installation drawing (up to
    ±perturb_m, ±perturb_rad, uniform) except the `held` ones, which keep their true pose."""
    tables: list[dict] = [{"id": "incl-1", "kind": "tilt", "position": [0.0, 0.0, 0.0]}] if tilt else []
    doc = {"site": {"name": "cal", "epoch_window_s": 0.05}, "sensor": tables}
    for s in sensors:
        moved = rng is not None and s["id"] not in held
        pos = s["position"] + (rng.uniform(-1, 1, 3) * perturb_m if moved else 0)
        ang = s["angles"] + (rng.uniform(-1, 1, 3) * perturb_rad if moved else 0)
        sig = {
            "distance": {"d": SIGMA["distance"]},
            "angles": {"theta": SIGMA["angles"], "phi": SIGMA["angles"]},
            "hybrid": {"d": SIGMA["hybrid_d"], "theta": SIGMA["hybrid_a"], "phi": SIGMA["hybrid_a"]},
        }[s["kind"]]
        tables.append(
            {
                "id": s["id"],
                "kind": s["kind"],
                "position": [float(v) for v in pos],
                "rotation": [float(v) for v in ang],
                "sigma": sig,
            }
        )
    return doc


def stations(rng, n=12):
    """(position, angles) of the body at n stations spread over the floor at 0.8–1.6 m."""
    return [
        (
            np.array([rng.uniform(1.5, 6.5), rng.uniform(1, 5), rng.uniform(0.8, 1.6)]),
            np.array([rng.normal(0, 0.2), rng.normal(0, 0.2), rng.uniform(-np.pi, np.pi)]),
        )
        for _ in range(n)
    ]


MOUNT = [0.0, 0.0, 0.4]  # the inclinometer's frame in the body's


def plan_document(estimate, datum="fixed", n_stations=12, sigma=0.0, window_ns=10**9, tilt=False):
    return {
        "calibration": {
            "method": "network",
            "estimate": estimate,
            "datum": datum,
            "body": [
                {
                    "id": "probe",
                    "targets": {k: list(v) for k, v in BODY.items()},
                    "sigma": sigma,
                    **({"tilt": "incl-1", "tilt_rotation": MOUNT} if tilt else {}),
                }
            ],
            "station": [
                {
                    "id": f"s{k + 1}",
                    "body": "probe",
                    "t_start_ns": T0 + 2 * k * window_ns,
                    "t_end_ns": T0 + (2 * k + 1) * window_ns,
                }
                for k in range(n_stations)
            ],
        }
    }


def observe(rng, sensors, poses, samples=3, noise=True, window_ns=10**9):
    """Each sensor's observations of every body target in view (in front of it, within 12 m)."""
    out = []
    seq = 0
    for k, (Xp, ang) in enumerate(poses):
        Rp = rotation(*ang)
        for label, p in BODY.items():
            X = Rp @ np.array(p) + Xp
            for s in sensors:
                R = rotation(*s["angles"])
                x = to_local(R, s["position"], X)
                d, th, ph = (float(v) for v in cartesian_to_spherical(x))
                if s["kind"] != "distance" and (x[2] <= 0 or d > 12):
                    continue
                if s["kind"] == "distance" and d > 12:
                    continue
                for j in range(samples):
                    t = T0 + 2 * k * window_ns + (j + 1) * window_ns // (samples + 2)
                    seq += 1
                    if s["kind"] == "distance":
                        sd = SIGMA["distance"]
                        val, cov = {"d": d + (rng.normal(0, sd) if noise else 0)}, np.array([[sd * sd]])
                    elif s["kind"] == "angles":
                        sa = SIGMA["angles"]
                        e = rng.normal(0, sa, 2) if noise else np.zeros(2)
                        val, cov = {"theta": th + e[0], "phi": ph + e[1]}, np.eye(2) * sa * sa
                    else:
                        sd, sa = SIGMA["hybrid_d"], SIGMA["hybrid_a"]
                        e = rng.normal(0, 1, 3) * [sd, sa, sa] if noise else np.zeros(3)
                        val = {"d": d + e[0], "theta": th + e[1], "phi": ph + e[2]}
                        cov = np.diag([sd * sd, sa * sa, sa * sa])
                    out.append(Observation("cal", s["id"], label, t, seq, s["kind"], val, cov, {}))
    return out


def observe_tilt(rng, poses, sigma=1e-4, samples=3, noise=True, window_ns=10**9):
    """The body's inclinometer (sensor incl-1, mounted at MOUNT) at each station."""
    from lvmd.fusion.equations import tilt_of

    out = []
    for k, (_, ang) in enumerate(poses):
        roll, pitch = tilt_of(rotation(*ang) @ rotation(*MOUNT))
        for j in range(samples):
            t = T0 + 2 * k * window_ns + (j + 1) * window_ns // (samples + 2)
            e = rng.normal(0, sigma, 2) if noise else np.zeros(2)
            out.append(
                Observation(
                    "cal",
                    "incl-1",
                    "probe",
                    t,
                    0,
                    "tilt",
                    {"roll": float(roll + e[0]), "pitch": float(pitch + e[1])},
                    np.eye(2) * sigma * sigma,
                    {},
                )
            )
    return out
