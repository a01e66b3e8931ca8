"""The book's robot protocol (book §2.4.2, Fig. 2.9; book_ch1-3.md A5) at the observation level:
a robot moves a receiver along straight lines at 10…1000 mm/s inside an iGPS-like network of
four rotary-laser transmitters in a C-shape 6–7 m away. Each transmitter spins at its own rate,
so its two angles of the receiver are taken at its own instants: a moving receiver is seen by the
four transmitters at four different places within one revolution.

This world skips the bytes (the R-LAT driver and simulator are tested end to end elsewhere); it
exists to validate the fusion modes: observations carry the true acquisition time, the noise of
the angles' σ, and the truth is known at every instant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvmd.geometry import cartesian_to_spherical, rotation, to_local
from lvmd.model import Observation

T0_NS = 1_800_000_000_000_000_000
SIGMA_ANGLE = 2.5e-5  # rad: ≈ 0.16 mm across at 6.5 m
REV_HZ = (40.1, 43.3, 46.7, 49.9)  # distinct rates, as real transmitters are set apart
CENTRE = np.array([0.0, 0.0, 1.0])


@dataclass
class Transmitter:
    id: str
    position: np.ndarray
    angles: tuple[float, float, float]  # (ω, φ, κ)
    rev_hz: float
    phase_s: float


def network(rng: np.random.Generator) -> list[Transmitter]:
    """Four transmitters on a C around the robot, 6–7 m from the work volume's centre, each
    facing it (local x towards the centre, z up)."""
    out = []
    for k, az in enumerate(np.radians([-75.0, -25.0, 25.0, 75.0])):
        r = rng.uniform(6.0, 7.0)
        pos = CENTRE + np.array([r * np.cos(az), r * np.sin(az), rng.uniform(0.5, 1.5)])
        kappa = float(np.arctan2(-pos[1], -pos[0]))
        out.append(Transmitter(f"tx-{k + 1}", pos, (0.0, 0.0, kappa), REV_HZ[k], rng.uniform(0, 1 / REV_HZ[k])))
    return out


def site_document(txs: list[Transmitter], mode: str = "epoch", window_s: float = 0.02, accel: float = 0.15) -> dict:
    """The site of the network; `accel` = √q of the tracker, by the rule of thumb √q ≈ a_max·√T
    (a_max = 2 m/s² of the robot, T ≈ 5.5 ms between observations)."""
    return {
        "site": {"name": "robot", "epoch_window_s": window_s},
        "fusion": {"mode": mode, "dynamic_accel": accel},
        "sensor": [
            {
                "id": t.id,
                "system": t.id,
                "kind": "angles",
                "position": list(map(float, t.position)),
                "rotation": list(t.angles),
                "sigma": {"theta": SIGMA_ANGLE, "phi": SIGMA_ANGLE},
            }
            for t in txs
        ],
    }


def line_motion(speed: float, length: float = 1.0, accel: float = 2.0, axis: int = 0):
    """Back and forth along `axis` over `length` with a trapezoidal speed profile (robot moves
    accelerate; `accel` m/s²). Returns X(t) for t in s, vectorised, and one cycle's duration."""
    t_acc = speed / accel
    d_acc = 0.5 * accel * t_acc**2
    if 2 * d_acc > length:  # never reaches the speed: a triangle profile
        t_acc = np.sqrt(length / accel)
        d_acc, speed = length / 2, accel * t_acc
    t_flat = (length - 2 * d_acc) / speed
    leg = 2 * t_acc + t_flat

    def s_of(tau):  # distance along one leg
        tau = np.clip(tau, 0, leg)
        return np.where(
            tau < t_acc,
            0.5 * accel * tau**2,
            np.where(tau < t_acc + t_flat, d_acc + speed * (tau - t_acc), length - 0.5 * accel * (leg - tau) ** 2),
        )

    def X(t):
        t = np.asarray(t, float)
        k, tau = np.divmod(t, leg)
        s = np.where(k % 2 == 0, s_of(tau), length - s_of(tau))
        out = np.tile(CENTRE - np.eye(3)[axis] * length / 2, (*t.shape, 1))
        out[..., axis] += s
        return out

    return X, 2 * leg


def observe(
    txs: list[Transmitter], X, duration_s: float, rng: np.random.Generator, sigma: float = SIGMA_ANGLE
) -> list[Observation]:
    """Every transmitter's angles of the receiver once per revolution at its own instants, in time
    order, with noise σ."""
    obs = []
    for t in txs:
        times = t.phase_s + np.arange(0.0, duration_s, 1.0 / t.rev_hz)
        _d, th, ph = cartesian_to_spherical(to_local(rotation(*t.angles), t.position, X(times)))
        th = th + rng.normal(0, sigma, len(times))
        ph = ph + rng.normal(0, sigma, len(times))
        for k, (tt, a, b) in enumerate(zip(times, th, ph, strict=True)):
            obs.append(
                Observation(
                    "robot",
                    t.id,
                    "R",
                    T0_NS + round(tt * 1e9),
                    k,
                    "angles",
                    {"theta": float(a), "phi": float(b)},
                    np.eye(2) * sigma**2,
                    {},
                )
            )
    obs.sort(key=lambda o: o.t_ns)
    return obs


def truth_at(X, t_ns) -> np.ndarray:
    return X((np.asarray(t_ns, np.int64) - T0_NS) / 1e9)
