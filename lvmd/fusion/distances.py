"""Multilateration by the cooperative GLS (`lvmd.fusion.gls`) with distance rows only: weighted
Gauss–Newton with Levenberg–Marquardt damping (book eqs. 3.9–3.10, 8.37–8.45 with
P = diag(σ_i⁻²); covariance eq. 8.42), vectorised over epochs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvmd.fusion import gls
from lvmd.fusion.multilateration import DistanceBatch

STATUS_OK = "ok"
STATUS_UNOBSERVABLE = "unobservable"  # too few distances


@dataclass
class BatchSolution:
    x: np.ndarray  # (B, 3)
    cov: np.ndarray  # (B, 3, 3) (Jᵀ W J)⁻¹ at the solution, m²
    chi2: np.ndarray  # (B,) Σ w_i r_i²
    dof: np.ndarray  # (B,) n − 3
    n_obs: np.ndarray  # (B,)
    iterations: np.ndarray  # (B,)
    residuals: np.ndarray  # (B, N) measured − computed, m (0 on padding)
    status: np.ndarray  # (B,) of STATUS_* strings

    @property
    def ok(self) -> np.ndarray:
        return self.status == STATUS_OK


def solve_distances(
    batch: DistanceBatch, x0: np.ndarray | None = None, max_iter: int = 50, tol_m: float = 1e-9, min_obs: int = 4
) -> BatchSolution:
    """Fuse every epoch of `batch` (book eqs. 3.9–3.10; covariance eq. 8.42) with the cooperative
    GLS engine (`lvmd.fusion.gls`, distance rows only), and require `min_obs` distances."""
    B, N = batch.d.shape
    ob = gls.ObsBatch.allocate(B, N, 0, 0)
    ob.d_pos[:], ob.d_val[:], ob.d_var[:], ob.d_mask[:] = batch.anchors, batch.d, batch.sigma**2, batch.mask
    ob.d_front[:] = batch.front if batch.front is not None else np.array([0.0, 0.0, -1.0])
    sol = gls.solve(ob, x0=x0, max_iter=max_iter, tol_m=tol_m)
    n_obs = batch.mask.sum(axis=1)
    status = sol.status.copy()
    status[n_obs < min_obs] = STATUS_UNOBSERVABLE
    g = np.linalg.norm(sol.x[:, None, :] - batch.anchors, axis=-1)
    return BatchSolution(
        x=sol.x,
        cov=sol.cov,
        chi2=sol.chi2,
        dof=n_obs - 3,
        n_obs=n_obs,
        iterations=sol.iterations,
        residuals=np.where(batch.mask, batch.d - g, 0.0),
        status=status,
    )
