"""Ultrasound (Cricket) time-of-flight correction (book ch. 7, §7.2.5), with the error model of
`lvmd.sensors.ultrasound` (book eq. 7.6).
The iterative on-line correction (§7.2.5.1): distances from the raw TOFs, trilaterate, misalignment
θ_i = acos((z_i − z_P)/d_i) (eq. 7.7, parallel faces), TOF_i = TOF_i^raw − TOF-Error(d_i, θ_i)
(eq. 7.8, always from the raw TOF), repeat until P moves by less than 1 mm.
The one-factor model of Moore et al. (eq. 7.9) is kept for comparison: d = 49.671 + 0.00096·s·TOF.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvmd.fusion.distances import solve_distances
from lvmd.fusion.multilateration import DistanceBatch
from lvmd.sensors.ultrasound import K_FULL, in_domain, tof_error_us


@dataclass
class Correction:
    x: np.ndarray  # final position, m
    d_mm: np.ndarray  # corrected distances
    theta_deg: np.ndarray
    correction_mm: np.ndarray  # C_i = d_corrected − d_raw (negative when the raw distance was long)
    positions: list[np.ndarray]  # P(1), P(2), … one per localisation
    iterations: int
    converged: bool
    extrapolated: np.ndarray  # links outside the model's domain


def correct_tofs(
    anchors_m: np.ndarray,
    tof_us: np.ndarray,
    s_m_s: float,
    sigma_m: float = 0.005,
    tol_mm: float = 1.0,
    max_iter: int = 10,
    K=K_FULL,
) -> Correction:
    """The iterative procedure of book §7.2.5.1 for one target, with the fusion's trilateration."""
    anchors_m = np.asarray(anchors_m, float)
    tof1 = np.asarray(tof_us, float)
    n = len(tof1)
    down = np.tile([0.0, 0.0, -1.0], (1, n, 1))
    tof = tof1.copy()
    positions: list[np.ndarray] = []
    theta = np.zeros(n)
    d_mm = s_m_s * tof * 1e-3
    converged = False
    for _ in range(max_iter):
        d_mm = s_m_s * tof * 1e-3
        sol = solve_distances(
            DistanceBatch(anchors_m[None], d_mm[None] / 1000.0, np.full((1, n), sigma_m), np.ones((1, n), bool), down)
        )
        P = sol.x[0]
        positions.append(P)
        cosang = np.clip((anchors_m[:, 2] - P[2]) * 1000.0 / d_mm, -1.0, 1.0)
        theta = np.degrees(np.arccos(cosang))  # eq. 7.7
        if len(positions) > 1 and np.linalg.norm(positions[-1] - positions[-2]) * 1000.0 < tol_mm:
            converged = True
            break
        tof = tof1 - tof_error_us(d_mm, theta, K)  # eq. 7.8
    d_raw = s_m_s * tof1 * 1e-3
    return Correction(
        positions[-1], d_mm, theta, d_mm - d_raw, positions, len(positions), converged, ~in_domain(d_mm, theta)
    )
