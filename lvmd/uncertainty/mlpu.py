"""Law of propagation of uncertainty for a least-squares adjustment (book §8.7.2).

For the linearised multilateration A Δx = Δd + v with weights P (book eqs. 8.61–8.69) and the
inputs' own uncertainties — distances Σ_d, sensor (beacon) coordinates Σ_B through J_B (eq. 8.71),
bias corrections Σ_C through J_C = −I (eq. 8.72) — the estimate's covariance is the sandwich
    Σ_x = K (Σ_d + J_B Σ_B J_Bᵀ + J_C Σ_C J_Cᵀ) Kᵀ,   K = (Aᵀ P A)⁻¹ Aᵀ P,
which is book eq. 8.74 when P = Σ_d⁻¹ (book_ch6-8 §3.7.2 [DERIVED]).
"""

from __future__ import annotations

import numpy as np


def beacon_jacobian(anchors: np.ndarray, x: np.ndarray) -> np.ndarray:
    """J_B (n × 3n) of book eq. 8.71: row i holds (a_i − x)/G_i in the columns of beacon i."""
    anchors = np.asarray(anchors, float)
    n = len(anchors)
    diff = anchors - np.asarray(x, float)
    g = np.linalg.norm(diff, axis=1)
    J = np.zeros((n, 3 * n))
    for i in range(n):
        J[i, 3 * i : 3 * i + 3] = diff[i] / g[i]
    return J


def adjustment_covariance(
    A: np.ndarray,
    P: np.ndarray,
    Sigma_d: np.ndarray,
    J_B: np.ndarray | None = None,
    Sigma_B: np.ndarray | None = None,
    J_C: np.ndarray | None = None,
    Sigma_C: np.ndarray | None = None,
) -> np.ndarray:
    """Σ_x = K (Σ_d + J_B Σ_B J_Bᵀ + J_C Σ_C J_Cᵀ) Kᵀ with K = (AᵀPA)⁻¹AᵀP (book eq. 8.74 generalised)."""
    K = np.linalg.solve(A.T @ P @ A, A.T @ P)
    S = np.array(Sigma_d, float)
    if J_B is not None:
        S = S + J_B @ Sigma_B @ J_B.T
    if J_C is not None:
        S = S + J_C @ Sigma_C @ J_C.T
    return K @ S @ K.T
