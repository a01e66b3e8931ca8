"""Judging and planning an MScMS-I calibration (book §5.5.4): the localisation error ε of a layout
against a reference one after a robust rigid fit (eq. 5.15), and the acquisition's timing plan
(Table 5.1's model)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Huber's tuning constant (95 % efficiency under normal errors)
HUBER_K = 1.345


def weighted_rigid_fit(X: np.ndarray, Y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising Σ w_i ‖Y_i − (R X_i + t)‖², R a rotation (weighted Kabsch)."""
    cx, cy = (w @ X) / w.sum(), (w @ Y) / w.sum()
    U, _, Vt = np.linalg.svd(((Y - cy) * w[:, None]).T @ (X - cx))
    D = np.eye(X.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    return R, cy - R @ cx


def robust_rigid_fit(X: np.ndarray, Y: np.ndarray, iterations: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The book's "Robust Least Squares" roto-translation (§5.5.4, after Andersen 2008), as
    iteratively re-weighted least squares with Huber weights on each point's residual norm,
    scaled by 1.4826 × its median: (R, t, final weights)."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    w = np.ones(len(X))
    R, t = weighted_rigid_fit(X, Y, w)
    for _ in range(iterations):
        r = np.linalg.norm(Y - (X @ R.T + t), axis=1)
        scale = 1.4826 * float(np.median(r))
        if scale <= 1e-15:
            break
        u = r / (HUBER_K * scale)
        w_new = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-300))
        R, t = weighted_rigid_fit(X, Y, w_new)
        if np.allclose(w_new, w, atol=1e-9):
            break
        w = w_new
    return R, t, w


def epsilon(X: np.ndarray, reference: np.ndarray) -> float:
    """Book eq. 5.15: ε = √(Σ‖x_i − X_i‖²/N), x the computed layout after its robust rigid fit
    onto the reference layout X (a rigid motion only: no scale, no reflection)."""
    R, t, _ = robust_rigid_fit(X, reference)
    r = np.asarray(reference, float) - (np.asarray(X, float) @ R.T + t)
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1))))


@dataclass
class TimingPlan:
    """Table 5.1's model of an MScMS-I session: set-up, then per station a dwell and a handling."""

    setup_s: float
    stations: int
    dwell_s: float
    handling_s: float

    @property
    def acquisition_s(self) -> float:
        return self.stations * (self.dwell_s + self.handling_s)


#: the book's handling between placements: 1.5 min where each placement must be positioned
#: carefully (procedure 1), 30 s otherwise (§5.5.4); set-up: every placement located in advance
#: ("2 h", "up to some hours") against software start-up (1 min)
HANDLING_S = {"mscms1-anchored": 90.0, "mscms1-free": 30.0, "mscms1-planar": 30.0}
SETUP_S = {"mscms1-anchored": 2 * 3600.0, "mscms1-free": 60.0, "mscms1-planar": 60.0}


def timing_plan(method: str, stations: int = 7, dwell_s: float = 30.0) -> TimingPlan:
    """The timing of a session planned for `method` (book Table 5.1's model)."""
    return TimingPlan(SETUP_S[method], stations, dwell_s, HANDLING_S[method])
