"""Probe pre-calibration by pivoting (issue 12 item 2): the probe turned about its tip seated in a
cone, so every pose (R_i, X_i) of its frame puts the tip at one fixed point:
    R_i t + X_i = c     for all i,
linear in the tip offset t (body frame) and the pivot point c (global): the stacked [R_i  −I] [t; c]
= −X_i, solved by GLS with each pose's position covariance. A single target turned about the tip
gives the sphere fit instead: points X_i on ‖X_i − c‖ = r, solved for (c, r) by Gauss–Newton from
the algebraic (Kåsa) fit. Both return their covariance and the χ² of the fit."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PivotResult:
    tip: np.ndarray  # the tip in the body frame (pivoting) or the radius as [r] (sphere fit)
    centre: np.ndarray  # the pivot point, global
    cov: np.ndarray  # of (tip, centre) or (centre, r)
    chi2: float
    dof: int


def pivot(R: np.ndarray, X: np.ndarray, cov_X: np.ndarray | None = None) -> PivotResult:
    """Tip offset and pivot point from poses R (N, 3, 3), X (N, 3) with position covariances
    cov_X (N, 3, 3) (default: 1 mm² isotropic). Needs ≥ 2 poses of different orientation."""
    N = len(X)
    if N < 2:
        raise ValueError("pivoting needs at least two poses")
    C = np.broadcast_to(np.eye(3) * 1e-6, (N, 3, 3)) if cov_X is None else np.asarray(cov_X)
    A = np.concatenate([R, -np.broadcast_to(np.eye(3), (N, 3, 3))], axis=2)  # (N, 3, 6)
    W = np.linalg.inv(C)
    Nm = np.einsum("nji,njk,nkl->il", A, W, A)
    g = np.einsum("nji,njk,nk->i", A, W, -X)
    if np.linalg.cond(Nm) > 1e12:
        raise ValueError("the poses do not determine the tip: turn the probe about more than one axis")
    Q = np.linalg.inv(Nm)
    sol = Q @ g
    r = -X - np.einsum("nij,j->ni", A, sol)
    chi2 = float(np.einsum("ni,nij,nj->", r, W, r))
    return PivotResult(sol[:3], sol[3:], Q, chi2, 3 * N - 6)


def sphere_fit(P: np.ndarray, sigma: float = 1e-3) -> PivotResult:
    """Centre and radius of the sphere through points P (N, 3), each coordinate with σ `sigma`."""
    P = np.asarray(P, float)
    if len(P) < 4:
        raise ValueError("a sphere fit needs at least four points")
    # Kåsa: ‖P‖² = 2 P·c + (r² − ‖c‖²), linear in (c, k)
    A = np.column_stack([2 * P, np.ones(len(P))])
    sol, *_ = np.linalg.lstsq(A, np.sum(P * P, axis=1), rcond=None)
    c = sol[:3]
    r = float(np.sqrt(max(sol[3] + c @ c, 0.0)))
    for _ in range(20):
        v = P - c
        dist = np.linalg.norm(v, axis=1)
        u = v / dist[:, None]
        J = np.column_stack([-u, -np.ones(len(P))])  # ∂(r − ‖P − c‖)/∂(c, r) with the sign of the residual
        res = dist - r
        step, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c, r = c + step[:3], r + step[3]
        if np.max(np.abs(step)) < 1e-14:
            break
    v = P - c
    dist = np.linalg.norm(v, axis=1)
    J = np.column_stack([v / dist[:, None], np.ones(len(P))])
    Q = np.linalg.inv(J.T @ J) * sigma * sigma
    res = dist - r
    return PivotResult(np.array([r]), c, Q, float(res @ res) / sigma**2, len(P) - 4)
