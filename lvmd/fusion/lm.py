"""Vectorised Levenberg–Marquardt over the epochs of a batch (the iteration of seed 000 eq. 36):
Gauss–Newton steps on `equations.System`, damped, the angular weights re-evaluated at each iterate."""

from __future__ import annotations

import numpy as np

from lvmd.fusion.equations import System


def levenberg_marquardt(
    sysm: System, x: np.ndarray, active: np.ndarray, max_iter: int, tol_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised Levenberg–Marquardt over epochs; a step is kept only if it lowers rᵀΩr."""
    B = x.shape[0]
    x = x.copy()
    lam = np.full(B, 1e-6)
    active = active.copy()
    iters = np.zeros(B, int)
    conv = np.zeros(B, bool)
    eye = np.eye(3)
    aW = sysm.angle_weights(x)
    H, g, cost, _ = sysm.normal(x, aW)
    for it in range(max_iter):
        if not active.any():
            break
        if B > 64 and active.sum() < B // 4:  # a few stragglers: finish them on a compact batch
            idx = np.nonzero(active)[0]
            xs, its, cs = levenberg_marquardt(
                System(sysm.b.take(idx)), x[idx], np.ones(len(idx), bool), max_iter - it, tol_m
            )
            x[idx], iters[idx], conv[idx] = xs, iters[idx] + its, cs
            break
        # whole-batch evaluations: cheaper than re-slicing the batch as epochs converge
        diag = np.einsum("bii->bi", H)
        floor = 1e-12 * diag.sum(axis=1, keepdims=True) + 1e-300  # keeps rank-deficient H solvable
        Hd = H + (lam[:, None] * np.maximum(diag, floor))[:, :, None] * eye
        Hd[~active] = eye
        step = np.linalg.solve(Hd, g[..., None])[..., 0]
        step[~active] = 0.0
        x_new = x + step
        cost_new = sysm.cost(x_new, aW)  # judged with the current weights
        better = active & (cost_new <= cost * (1 + 1e-12) + 1e-300)
        worse = active & ~better
        x[better] = x_new[better]
        lam[better] = np.maximum(lam[better] / 10, 1e-12)
        lam[worse] *= 10
        iters[active] += 1
        # a step below tol_m ends the iteration whether or not rounding let it lower the cost
        small = active & (np.linalg.norm(step, axis=1) < tol_m)
        stuck = worse & (lam > 1e8)
        done = small | stuck
        conv[done] = True
        active &= ~done
        aW = sysm.angle_weights(x)  # Ω re-evaluated at the new iterate
        H, g, cost, _ = sysm.normal(x, aW)
    return x, iters, conv
