"""Batched multilateration: target positions from distances to known sensor positions.

Model (book eq. 3.9 / 8.46, seed 000 eq. 14): d_i = ‖x − a_i‖ + ε_i, ε_i ~ N(0, σ_i²).
Solver: weighted Gauss–Newton with Levenberg–Marquardt damping (book eqs. 8.37–8.45 with
P = diag(σ_i⁻²)), vectorised over epochs with a row mask, so one call fuses thousands of epochs.
Stopping rule: an epoch has converged when its accepted step is below `tol_m` (default 1 nm), or
after `max_iter` iterations (then `converged` is False).

Starting point: the linearised difference system (each sphere equation minus their weighted mean).
When the sensors are (nearly) coplanar, as on a ceiling, that system has rank 2 and the point and
its mirror image through the sensors' plane fit the distances equally well (book_ch1-3 §4.2.3,
book_ch6-8 §3.5). The side is then taken from the sensors' boresights: targets lie in front of the
sensors that hear them. A solution that ends behind the network is reflected and re-solved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Relative out-of-plane spread below which a network counts as coplanar.
COPLANAR_RATIO = 1e-2
#: Normal matrices with a larger condition number are reported as degenerate geometry.
MAX_CONDITION = 1e10

STATUS_OK = "ok"
STATUS_UNOBSERVABLE = "unobservable"  # too few distances
STATUS_DEGENERATE = "degenerate"      # geometry does not determine the point
STATUS_NOT_CONVERGED = "not_converged"


@dataclass
class DistanceBatch:
    """B epochs of up to N distances each; masked-out rows are padding."""

    anchors: np.ndarray    # (B, N, 3) sensor positions X0, m
    d: np.ndarray          # (B, N) measured distances, m
    sigma: np.ndarray      # (B, N) standard uncertainties, m
    mask: np.ndarray       # (B, N) True where a row is real
    front: np.ndarray | None = None  # (B, N, 3) sensor boresights (unit), for the side choice

    @property
    def weights(self) -> np.ndarray:
        w = np.zeros_like(self.d)
        np.divide(1.0, self.sigma**2, out=w, where=self.mask & (self.sigma > 0))
        return w


@dataclass
class BatchSolution:
    x: np.ndarray           # (B, 3)
    cov: np.ndarray         # (B, 3, 3) (Jᵀ W J)⁻¹ at the solution, m²
    chi2: np.ndarray        # (B,) Σ w_i r_i²
    dof: np.ndarray         # (B,) n − 3
    n_obs: np.ndarray       # (B,)
    iterations: np.ndarray  # (B,)
    residuals: np.ndarray   # (B, N) measured − computed, m (0 on padding)
    status: np.ndarray      # (B,) of STATUS_* strings

    @property
    def ok(self) -> np.ndarray:
        return self.status == STATUS_OK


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
    return {"A": A, "dd": dd, "N": N, "T": T, "dx": dx, "x": np.asarray(x0, float) + dx, "v": v,
            "s0": s0, "cov": s0**2 * Ninv, "Ninv": Ninv}


def _network_frame(batch: DistanceBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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

    `frame` is `_network_frame(batch)` when the caller already has it."""
    w = batch.weights
    wsum = np.maximum(w.sum(axis=1), 1e-300)
    centroid, normal, ratio = frame if frame is not None else _network_frame(batch)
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
    basis3 = np.stack([t1, t2, normal], axis=2)          # (B, 3, 3) columns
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


def solve_distances(batch: DistanceBatch, x0: np.ndarray | None = None, max_iter: int = 50,
                    tol_m: float = 1e-9, min_obs: int = 4) -> BatchSolution:
    """Fuse every epoch of `batch` (book eqs. 3.9–3.10 by weighted LM/GN; covariance eq. 8.42)."""
    B, N = batch.d.shape
    w = batch.weights
    n_obs = batch.mask.sum(axis=1)
    status = np.full(B, STATUS_OK, dtype=object)
    status[n_obs < min_obs] = STATUS_UNOBSERVABLE
    frame = _network_frame(batch)
    x = initial_guess(batch, frame) if x0 is None else np.array(x0, dtype=float)
    x, iters, converged = _levenberg_marquardt(batch, x, w, max_iter, tol_m)

    # Mirror rejection: a point behind a (near-)planar network is reflected and re-solved.
    centroid, normal, ratio = frame
    behind = (np.sum((x - centroid) * normal, axis=1) < 0) & (ratio < 0.2)
    if behind.any():
        h = np.sum((x[behind] - centroid[behind]) * normal[behind], axis=1)
        xr = x[behind] - 2.0 * h[:, None] * normal[behind]
        sub = DistanceBatch(batch.anchors[behind], batch.d[behind], batch.sigma[behind], batch.mask[behind])
        xr, it2, conv2 = _levenberg_marquardt(sub, xr, w[behind], max_iter, tol_m)
        x[behind], iters[behind], converged[behind] = xr, iters[behind] + it2, conv2

    g, u = _predicted(x, batch.anchors)
    r = np.where(batch.mask, batch.d - g, 0.0)
    H = np.einsum("bni,bn,bnj->bij", u, w, u)
    cond = np.linalg.cond(H)
    bad_geom = ~np.isfinite(cond) | (cond > MAX_CONDITION)
    status[(status == STATUS_OK) & bad_geom] = STATUS_DEGENERATE
    status[(status == STATUS_OK) & ~converged] = STATUS_NOT_CONVERGED
    cov = np.full((B, 3, 3), np.nan)
    good = ~bad_geom
    cov[good] = np.linalg.inv(H[good])
    return BatchSolution(x=x, cov=cov, chi2=np.sum(w * r * r, axis=1), dof=n_obs - 3, n_obs=n_obs,
                         iterations=iters, residuals=r, status=status)


def _levenberg_marquardt(batch: DistanceBatch, x: np.ndarray, w: np.ndarray, max_iter: int,
                         tol_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised LM: per-epoch damping λ, a step is kept only if it lowers Σ w r²."""
    B = x.shape[0]
    lam = np.full(B, 1e-6)
    active = np.ones(B, dtype=bool)
    iters = np.zeros(B, dtype=int)
    converged = np.zeros(B, dtype=bool)
    g, u = _predicted(x, batch.anchors)
    r = np.where(batch.mask, batch.d - g, 0.0)
    cost = np.sum(w * r * r, axis=1)
    eye = np.eye(3)
    for _ in range(max_iter):
        if not active.any():
            break
        idx = np.nonzero(active)[0]
        ua, wa, ra = u[idx], w[idx], r[idx]
        H = np.einsum("bni,bn,bnj->bij", ua, wa, ua)
        gvec = np.einsum("bni,bn,bn->bi", ua, wa, ra)
        diagH = np.einsum("bii->bi", H)
        Hd = H + (lam[idx, None] * np.maximum(diagH, 1e-30))[:, :, None] * eye
        try:
            step = np.linalg.solve(Hd, gvec[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = np.einsum("bij,bj->bi", np.linalg.pinv(Hd), gvec)
        x_new = x[idx] + step
        g_new, u_new = _predicted(x_new, batch.anchors[idx])
        r_new = np.where(batch.mask[idx], batch.d[idx] - g_new, 0.0)
        cost_new = np.sum(wa * r_new * r_new, axis=1)
        better = cost_new <= cost[idx] * (1 + 1e-12) + 1e-300
        acc = idx[better]
        x[acc], u[acc], r[acc], cost[acc] = x_new[better], u_new[better], r_new[better], cost_new[better]
        lam[acc] = np.maximum(lam[acc] / 10.0, 1e-12)
        lam[idx[~better]] *= 10.0
        iters[idx] += 1
        small = np.linalg.norm(step, axis=1) < tol_m
        done = (better & small) | (lam[idx] > 1e8)
        converged[idx[better & small]] = True
        converged[idx[~better & (lam[idx] > 1e8)]] = True  # no further decrease is possible
        active[idx[done]] = False
    return x, iters, converged
