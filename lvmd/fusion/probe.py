"""Probe tip from two targets on its axis (book §3.1.2 eq. 3.6) and its covariance (book §8.7.3).

V = A + (B − A)·t with t = d(A−V)/d(A−B)                          (book eq. 3.6)
Σ_V = J Σ_E Jᵀ, J = ∂V/∂(A, B, d(A−V), d(A−B))                     (book eqs. 8.86–8.88)

The book prints ∂V/∂d(A−B) with a + sign (book_ch6-8 E20); the derivative is negative and is used
so here. Eq. 3.6 takes d(A−B) as the nominal probe parameter; the book's worked example (8.93)
evaluates J at the measured ‖B − A‖ (E22): pass that as `d_AB` to reproduce it. The live loop uses
the nominal value for both V and J, which is the exact linearisation of eq. 3.6 (V is linear in A, B).
A and B may be correlated: pass their joint 6×6 covariance.
"""

from __future__ import annotations

import numpy as np


def tip_jacobian(A: np.ndarray, B: np.ndarray, d_AV: float, d_AB: float) -> np.ndarray:
    """J (…, 3, 8) of book eq. 8.87 with the corrected sign of the d(A−B) column."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    t = d_AV / d_AB
    shape = np.broadcast(A, B).shape[:-1]
    J = np.zeros((*shape, 3, 8))
    eye = np.eye(3)
    J[..., :, 0:3] = (1.0 - t) * eye
    J[..., :, 3:6] = t * eye
    J[..., :, 6] = (B - A) / d_AB
    J[..., :, 7] = -(B - A) * d_AV / d_AB**2
    return J


def probe_tip(
    A: np.ndarray, B: np.ndarray, cov_AB: np.ndarray, d_AV: float, d_AB: float, sigma_d_AV: float, sigma_d_AB: float
) -> tuple[np.ndarray, np.ndarray]:
    """Tip V (…, 3) and Σ_V (…, 3, 3) by book eqs. 3.6 and 8.86.

    `cov_AB` is the joint (…, 6, 6) covariance of (A, B); the book's block-diagonal Σ_E (eq. 8.88)
    is the special case with zero cross blocks."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    V = A + (B - A) * (d_AV / d_AB)
    J = tip_jacobian(A, B, d_AV, d_AB)
    cov_AB = np.asarray(cov_AB, float)
    SE = np.zeros((*cov_AB.shape[:-2], 8, 8))
    SE[..., :6, :6] = cov_AB
    SE[..., 6, 6] = sigma_d_AV**2
    SE[..., 7, 7] = sigma_d_AB**2
    cov_V = J @ SE @ np.swapaxes(J, -1, -2)
    return V, cov_V


def joint_cov(cov_A: np.ndarray, cov_B: np.ndarray) -> np.ndarray:
    """Block-diagonal (…, 6, 6) covariance of independently localised A and B (book eq. 8.88)."""
    cov_A = np.asarray(cov_A, float)
    out = np.zeros((*cov_A.shape[:-2], 6, 6))
    out[..., :3, :3] = cov_A
    out[..., 3:, 3:] = cov_B
    return out
