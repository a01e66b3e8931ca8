"""Batched multilateration: target positions from distances to known sensor positions.

Model (book eq. 3.9 / 8.46, seed 000 eq. 14): d_i = ‖x − a_i‖ + ε_i, ε_i ~ N(0, σ_i²).
Pure distance geometry, no solver: the book's single Gauss–Newton step (`gauss_newton_step`),
the linearised starting point and the network frame used for the mirror choice. Distances are
fused by the cooperative GLS with distance rows only (`lvmd.fusion.distances.solve_distances`).

Starting point: the linearised difference system (each sphere equation minus their weighted mean).
When the sensors are (nearly) coplanar, as on a ceiling, that system has rank 2 and the point and
its mirror image through the sensors' plane fit the distances (nearly) equally well (book_ch1-3
§4.2.3, book_ch6-8 §3.5). The start is lifted to the side the sensors' boresights face; the GLS
(`gls.solve`) then also solves from the mirror side and keeps the lower χ², the boresights deciding
only between sides that fit equally well.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Relative out-of-plane spread below which a network counts as coplanar.
COPLANAR_RATIO = 1e-2


@dataclass
class DistanceBatch:
    """B epochs of up to N distances each; masked-out rows are padding."""

    anchors: np.ndarray  # (B, N, 3) sensor positions X0, m
    d: np.ndarray  # (B, N) measured distances, m
    sigma: np.ndarray  # (B, N) standard uncertainties, m
    mask: np.ndarray  # (B, N) True where a row is real
    front: np.ndarray | None = None  # (B, N, 3) sensor boresights (unit), for the side choice

    @property
    def weights(self) -> np.ndarray:
        w = np.zeros_like(self.d)
        np.divide(1.0, self.sigma**2, out=w, where=self.mask & (self.sigma > 0))
        return w


def _predicted(x: np.ndarray, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """‖x − a_i‖ and the unit vectors (x − a_i)/‖x − a_i‖, the Jacobian rows (book eq. 8.64)."""
    diff = x[:, None, :] - anchors
    g = np.linalg.norm(diff, axis=-1)
    u = diff / np.where(g > 0, g, 1.0)[..., None]
    return g, u


def gauss_newton_step(anchors: np.ndarray, d: np.ndarray, P: np.ndarray, x0: np.ndarray) -> dict:
    """One Gauss–Newton step of book §8.5 for a single epoch (eqs. 8.28–8.45).

    Returns the design matrix A (eq. 8.30, rows −(a_i − x0)/G_i⁰ = ∂G/∂x), reduced observations
    Δd (8.28), N = AᵀPA (8.38), T = AᵀPΔd (8.39), ΔX̂ (8.40), v = AΔX̂ − Δd (8.43), s̃₀ (8.44) and
    Σ̂ = s̃₀² N⁻¹ (8.45). P is the weight matrix (M×M)."""
    anchors = np.asarray(anchors, float)
    g0, u = _predicted(np.asarray(x0, float)[None, :], anchors[None])
    A = u[0]
    dd = np.asarray(d, float) - g0[0]
    N = A.T @ P @ A
    T = A.T @ P @ dd
    dx = np.linalg.solve(N, T)
    v = A @ dx - dd
    m, n = A.shape
    s0 = float(np.sqrt(v @ P @ v / (m - n)))
    Ninv = np.linalg.inv(N)
    return {
        "A": A,
        "dd": dd,
        "N": N,
        "T": T,
        "dx": dx,
        "x": np.asarray(x0, float) + dx,
        "v": v,
        "s0": s0,
        "cov": s0**2 * Ninv,
        "Ninv": Ninv,
    }


def network_frame(batch: DistanceBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted centroid, unit plane normal (pointing to the front side) and planarity ratio."""
    m = batch.mask.astype(float)
    cnt = np.maximum(m.sum(axis=1), 1.0)
    centroid = (batch.anchors * m[..., None]).sum(axis=1) / cnt[:, None]
    centered = (batch.anchors - centroid[:, None, :]) * m[..., None]
    _, s, vt = np.linalg.svd(centered, full_matrices=False)
    normal = vt[:, 2, :]
    ratio = s[:, 2] / np.maximum(s[:, 0], 1e-300)
    if batch.front is not None:
        front = (batch.front * m[..., None]).sum(axis=1)
    else:  # no boresights: assume the network looks at its own centroid's far side (down for z)
        front = np.tile(np.array([0.0, 0.0, -1.0]), (len(cnt), 1))
    flip = np.sum(normal * front, axis=1) < 0
    normal[flip] *= -1.0
    return centroid, normal, ratio


def initial_guess(batch: DistanceBatch, frame: tuple | None = None) -> np.ndarray:
    """Starting points from the linearised difference system, the front side for planar networks.

    `frame` is `network_frame(batch)` when the caller already has it."""
    w = batch.weights
    wsum = np.maximum(w.sum(axis=1), 1e-300)
    centroid, normal, ratio = frame if frame is not None else network_frame(batch)
    a = batch.anchors - centroid[:, None, :]
    a2 = np.sum(a * a, axis=-1)
    d2 = batch.d**2
    # Sphere i minus the weighted mean sphere: 2 (a_i − ā)·y = |a_i|² − d_i² − mean(|a|² − d²), y = x − c.
    rhs = a2 - d2
    rhs = rhs - (w * rhs).sum(axis=1, keepdims=True) / wsum[:, None]
    sw = np.sqrt(w)
    Amat = 2.0 * a * sw[..., None]
    b = rhs * sw
    # Planar networks: solve only in the plane, then lift off it by the mean sphere residual.
    planar = ratio < COPLANAR_RATIO
    e1 = np.where(np.abs(normal[:, :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    t1 = np.cross(normal, e1)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(normal, t1)
    basis3 = np.stack([t1, t2, normal], axis=2)  # (B, 3, 3) columns
    basis2 = basis3[:, :, :2]
    y = np.empty_like(centroid)
    if planar.any():
        A2 = Amat[planar] @ basis2[planar]
        sol2 = _lstsq(A2, b[planar])
        yp = np.einsum("bij,bj->bi", basis2[planar], sol2)
        r2 = np.sum((yp[:, None, :] - a[planar]) ** 2, axis=-1)
        h2 = (w[planar] * (d2[planar] - r2)).sum(axis=1) / wsum[planar]
        y[planar] = yp + np.sqrt(np.maximum(h2, 0.0))[:, None] * normal[planar]
    if (~planar).any():
        y[~planar] = _lstsq(Amat[~planar], b[~planar])
    return centroid + y


def _lstsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched minimum-norm least squares via the pseudo-inverse."""
    return np.einsum("bij,bj->bi", np.linalg.pinv(A), b)
