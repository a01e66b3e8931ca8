"""Targets on a rigid body: the fusion's observation model (`lvmd.fusion.equations`) at the
point X = R_P p_k + X_P on a rigid body (seed 003 eq. 18), differentiated with respect to the
sensor's pose, the body's pose and the target's body coordinates (seed 003 §3.7, digest [D]).

With ĥ(X; X0, R) the predicted rows and C = ∂ĥ/∂X (what `observation_rows` returns):
    ∂ĥ/∂X0 = −C,          ∂ĥ/∂α_s = C (v × w_α(s)),   v = X − X0
    ∂ĥ/∂X_P = C,          ∂ĥ/∂α_P = C (w_α(P) × R_P p),
    ∂ĥ/∂p = C R_P,
where w_α are the global axes of R = Rx(ω) Ry(φ) Rz(κ): ∂R/∂α = [w_α]× R, w_ω = e_x,
w_φ = Rx(ω) e_y, w_κ = Rx(ω) Ry(φ) e_z (seed 000 eq. 6). A distance does not depend on the
sensor's orientation (seed 003 footnote 2): a distance sensor has 3 pose parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvmd.fusion.equations import observation_rows
from lvmd.geometry import rotation


def rotations(angles: np.ndarray) -> np.ndarray:
    """R(ω, φ, κ) of each row of angles (…, 3) → (…, 3, 3) (lvmd.geometry.rotation, batched)."""
    a = np.asarray(angles, dtype=float)
    R = np.asarray(rotation(a[..., 0], a[..., 1], a[..., 2]))  # elementwise: (3, 3, …)
    return np.moveaxis(R, (0, 1), (-2, -1))


def axes(angles: np.ndarray) -> np.ndarray:
    """(…, 3, 3): column α is w_α, the global axis of the rotation by angle α (module docstring)."""
    a = np.asarray(angles, dtype=float)
    w, p = a[..., 0], a[..., 1]
    cw, sw, cp, sp = np.cos(w), np.sin(w), np.cos(p), np.sin(p)
    W = np.zeros((*a.shape[:-1], 3, 3))
    W[..., 0, 0] = 1.0
    W[..., 1, 1], W[..., 2, 1] = cw, sw
    W[..., 0, 2], W[..., 1, 2], W[..., 2, 2] = sp, -sw * cp, cw * cp
    return W


@dataclass
class Rows:
    """One kind's observations, linearised: residuals r (N, m), covariances S (N, m, m) and the
    Jacobians of the predicted rows with respect to each parameter block."""

    r: np.ndarray
    S: np.ndarray
    d_sensor_pos: np.ndarray  # (N, m, 3)
    d_sensor_ang: np.ndarray  # (N, m, 3); zero for distances
    d_station_pos: np.ndarray  # (N, m, 3)
    d_station_ang: np.ndarray  # (N, m, 3)
    d_target: np.ndarray  # (N, m, 3)


def body_rows(
    kind: str,
    val: np.ndarray,
    cov: np.ndarray,
    X0: np.ndarray,
    sensor_angles: np.ndarray,
    Xp: np.ndarray,
    station_angles: np.ndarray,
    p: np.ndarray,
) -> Rows:
    """The rows of N observations of one kind, each of a target at body coordinates p (N, 3) on a
    body at pose (Xp, station_angles), by a sensor at pose (X0, sensor_angles) (module docstring)."""
    R = rotations(sensor_angles)
    Rp = rotations(station_angles)
    Rpp = (Rp @ p[..., None])[..., 0]
    X = Rpp + Xp
    r, C, S = observation_rows(kind, val, cov, X0, R, X)
    Ws, Wp = axes(sensor_angles), axes(station_angles)
    v = X - X0
    if kind == "distance":
        d_ang = np.zeros_like(C)
    else:
        d_ang = np.stack([(C @ np.cross(v, Ws[..., :, a])[..., None])[..., 0] for a in range(3)], axis=-1)
    d_pang = np.stack([(C @ np.cross(Wp[..., :, a], Rpp)[..., None])[..., 0] for a in range(3)], axis=-1)
    return Rows(r, S, -C, d_ang, C, d_pang, C @ Rp)
