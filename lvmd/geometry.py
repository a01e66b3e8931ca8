"""Frames and angle conventions (DESIGN.md §4).

Global frame O-XYZ; a sensor's local frame maps to it by X = R x + X0 (seed 000 eq. 5) with
R(ω, φ, κ) = Rx(ω) Ry(φ) Rz(κ) exactly as seed 000 eq. 6 / seed 001 eq. 2. A sensor's local +z
is its boresight (the direction it faces); sensors see targets in front of them.
"""

from __future__ import annotations

import numpy as np


def rotation(omega: float | np.ndarray, phi: float | np.ndarray, kappa: float | np.ndarray) -> np.ndarray:
    """R(ω, φ, κ) of seed 000 eq. 6: counter-clockwise ω about x, then φ about the new y, then κ
    about the new z. Columns are the local axes expressed in the global frame. Elementwise for
    arrays of angles: then (3, 3, …)."""
    cw, sw = np.cos(omega), np.sin(omega)
    cp, sp = np.cos(phi), np.sin(phi)
    ck, sk = np.cos(kappa), np.sin(kappa)
    return np.array(
        [
            [cp * ck, -cp * sk, sp],
            [cw * sk + sw * sp * ck, cw * ck - sw * sp * sk, -sw * cp],
            [sw * sk - cw * sp * ck, sw * ck + cw * sp * sk, cw * cp],
        ]
    )


def angles_of(R: np.ndarray) -> np.ndarray:
    """(ω, φ, κ) of R = Rx(ω) Ry(φ) Rz(κ) (seed 003 §2.2 [D]): φ = asin R13, ω = atan2(−R23, R33),
    κ = atan2(−R12, R11); ω, κ in (−π, π], φ in [−π/2, π/2]."""
    return np.array(
        [np.arctan2(-R[1, 2], R[2, 2]), np.arcsin(np.clip(R[0, 2], -1.0, 1.0)), np.arctan2(-R[0, 1], R[0, 0])]
    )


def to_global(R: np.ndarray, X0: np.ndarray, x_local: np.ndarray) -> np.ndarray:
    """X = R x + X0 (seed 000 eq. 5); x_local may be (..., 3)."""
    return np.asarray(x_local) @ np.asarray(R).T + np.asarray(X0)


def to_local(R: np.ndarray, X0: np.ndarray, X: np.ndarray) -> np.ndarray:
    """x = Rᵀ (X − X0), the inverse of seed 000 eq. 5; X may be (..., 3)."""
    return (np.asarray(X) - np.asarray(X0)) @ np.asarray(R)


def cartesian_to_spherical(x_local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d, θ, φ) of local vectors: θ = atan2(y, x), φ = asin(z / |x|) (DESIGN.md §4)."""
    v = np.asarray(x_local, dtype=float)
    d = np.linalg.norm(v, axis=-1)
    theta = np.arctan2(v[..., 1], v[..., 0])
    phi = np.arcsin(np.clip(v[..., 2] / np.where(d > 0, d, 1.0), -1.0, 1.0))
    return d, theta, phi


def spherical_to_cartesian(d: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Local vector from (d, θ, φ), the inverse of `cartesian_to_spherical`."""
    d, theta, phi = (np.asarray(a, dtype=float) for a in (d, theta, phi))
    c = np.cos(phi)
    return np.stack([d * c * np.cos(theta), d * c * np.sin(theta), d * np.sin(phi)], axis=-1)


def off_axis_angle(boresight: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Angle between a sensor's boresight (unit) and a direction vector, in rad."""
    direction = np.asarray(direction, dtype=float)
    n = np.linalg.norm(direction, axis=-1)
    cosang = np.sum(direction * np.asarray(boresight), axis=-1) / np.where(n > 0, n, 1.0)
    return np.arccos(np.clip(cosang, -1.0, 1.0))


def rigid_fit(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t with X ≈ R P + t in least squares (Kabsch: the SVD of the centred cross-covariance,
    a reflection excluded); one point: R = I, t = X − P."""
    P, X = np.asarray(P, float), np.asarray(X, float)
    if len(P) == 1:
        return np.eye(3), X[0] - P[0]
    cp, cx = P.mean(0), X.mean(0)
    U, _, Vt = np.linalg.svd((P - cp).T @ (X - cx))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cx - R @ cp
