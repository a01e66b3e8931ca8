"""The adjustment core of the calibration (issue 12 item 2): sparse Levenberg–Marquardt on
whitened rows, an explicit datum, the covariance after the datum, and Baarda's data snooping.

A `Problem` says how to linearise at x: whitened residuals e = L⁻¹(observed − predicted) and the
whitened Jacobian A = L⁻¹ ∂predicted/∂x (sparse), with L Lᵀ each observation's covariance (the
MLPU, seed 003 eqs. 4–5, 32–34: re-evaluated at every iterate). Each step solves
    [N + λ D   G] [δ]   [Aᵀ e]
    [Gᵀ        0] [μ] = [  0 ],     N = AᵀA, D = diag N (Marquardt's column scaling),
where G holds the datum's inner constraints (none when held sensors fix the frame). At the
solution, with λ = 0: Q_xx is the upper-left block of the inverse (the covariance in that datum),
χ² = eᵀe, dof = n − u + rank(G), s0 = √(χ²/dof); per row the redundancy number
r_i = 1 − (A Q Aᵀ)_ii, the standardised residual w_i = e_i/√r_i (Baarda's w-test) and the minimal
detectable bias ∇_i = δ0/√r_i in σ of the row (δ0 = 4.13: α0 = 0.1 %, power 80 %).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from lvmd.distributions import chi2_ppf

#: Baarda's w-test: |w| above this (α0 = 0.1 %, two-sided) flags an outlier.
W_CRIT = 3.29
#: Non-centrality for α0 = 0.1 % and power 80 % (Baarda): the MDB is δ0/√r σ.
DELTA0 = 4.13


@dataclass
class Linearized:
    e: np.ndarray  # (n,) whitened residuals
    A: sp.csr_matrix  # (n, u) whitened Jacobian of the predictions
    #: the whitening used (opaque to the solver): a trial step is judged with the current one
    whitening: Any = None


@dataclass
class Problem:
    x0: np.ndarray
    #: linearize(x, whitening=None): at x, with the weights of x or with `whitening` held
    linearize: Callable[..., Linearized]
    #: the datum's inner constraints at x (u, k), or None when the frame is held
    constraints: Callable[[np.ndarray], np.ndarray | None]
    #: how far a step may go and still count as converged, per parameter (m or rad)
    tol: np.ndarray


@dataclass
class Solution:
    x: np.ndarray
    Q: np.ndarray  # (u, u) covariance in the datum
    e: np.ndarray
    chi2: float
    dof: int
    s0: float
    iterations: int
    converged: bool
    redundancy: np.ndarray  # (n,)
    w: np.ndarray  # (n,) standardised residuals
    mdb_sigma: np.ndarray  # (n,) minimal detectable bias in σ of the row
    datum_defect: int
    log: list[dict]
    #: (χ², dof) of the adjustment of all observations when data snooping then set some aside
    before_snooping: tuple[float, int] | None = None

    def global_test(self, alpha: float = 0.05) -> dict:
        """The global test (two-sided χ²) of the model: of all observations when data snooping
        followed (Baarda's order: detection by the global test, then localisation by w-tests;
        after the largest residuals are set aside the χ² of the rest is biased low, ≈ 1–2 % at
        |w| > 3.29, and its lower bound would fail on clean data), else of this adjustment."""
        chi2, dof = self.before_snooping or (self.chi2, self.dof)
        return global_test(chi2, dof, alpha) | {"of": "all observations" if self.before_snooping else "this adjustment"}


def global_test(chi2: float, dof: int, alpha: float = 0.05) -> dict:
    """χ² of an adjustment against its two-sided χ²(dof) interval at α."""
    lo, hi = (float(chi2_ppf(q, dof)) for q in (alpha / 2, 1 - alpha / 2)) if dof > 0 else (0.0, 0.0)
    return {"chi2": chi2, "dof": dof, "alpha": alpha, "interval": [lo, hi], "passed": lo <= chi2 <= hi}


class Undetermined(ArithmeticError):
    """The normal equations are singular: the parameters `columns` of x are not fixed by the
    observations and the datum (a sensor seen at too few stations, a station seen by too few
    sensors). The caller names them (lvmd.calibration.network)."""

    def __init__(self, columns: np.ndarray) -> None:
        self.columns = columns
        super().__init__(f"{len(columns)} parameter(s) not determined by the observations and the datum")


#: Above this many unknowns the null space is not computed densely: only unobserved columns are named.
DENSE_NULL_SPACE_MAX = 4000


def undetermined_columns(A: sp.csr_matrix, G: np.ndarray | None, rtol: float = 1e-9) -> np.ndarray:
    """The columns of x that take part in the null space of [A; Gᵀ]: the directions δ with Aδ = 0
    and Gᵀδ = 0 that no observation or datum constraint sees. From the eigenvectors of the
    column-scaled N + G Gᵀ whose eigenvalues are below `rtol` of the largest; a column counts when
    its share of such a unit vector is above 1 %."""
    d = np.asarray(A.multiply(A).sum(axis=0)).ravel()
    blind = np.flatnonzero(d <= 0.0)
    u = A.shape[1]
    if u > DENSE_NULL_SPACE_MAX:
        return blind
    N = (A.T @ A).toarray()
    if G is not None and G.shape[1]:
        N += G @ G.T * (np.max(d) if d.size and np.max(d) > 0 else 1.0)
    s = 1.0 / np.sqrt(np.where(np.diag(N) > 0, np.diag(N), 1.0))
    vals, vecs = np.linalg.eigh(N * s[:, None] * s[None, :])
    null = vecs[:, vals < rtol * max(float(vals[-1]), 1e-300)]
    involved = np.flatnonzero(np.sum(null**2, axis=1) > 1e-2) if null.size else np.array([], int)
    return np.union1d(blind, involved)


def _factor(M: sp.csc_matrix, A: sp.csr_matrix, G: np.ndarray | None):
    try:
        return spla.splu(M)
    except RuntimeError:  # "Factor is exactly singular": say which parameters
        raise Undetermined(undetermined_columns(A, G)) from None


def _bordered(M: sp.spmatrix, G: np.ndarray | None) -> sp.csc_matrix:
    if G is None or G.shape[1] == 0:
        return sp.csc_matrix(M)
    Gs = sp.csr_matrix(G)
    blocks: list[list[Any]] = [[M, Gs], [Gs.T, None]]
    return sp.csc_matrix(sp.bmat(blocks))


def _step(lin: Linearized, G: np.ndarray | None, lam: float) -> np.ndarray:
    A = lin.A
    N = (A.T @ A).tocsr()
    d = N.diagonal()
    d = np.where(d > 0, d, 1.0)
    M = N + sp.diags(lam * d)
    rhs = A.T @ lin.e
    k = 0 if G is None else G.shape[1]
    sol = _factor(_bordered(M, G), A, G).solve(np.concatenate([rhs, np.zeros(k)]))
    return sol[: A.shape[1]]


def covariance(A: sp.csr_matrix, G: np.ndarray | None) -> np.ndarray:
    """Q_xx: the upper-left block of the bordered normal matrix's inverse (undamped)."""
    u = A.shape[1]
    lu = _factor(_bordered((A.T @ A).tocsr(), G), A, G)
    k = 0 if G is None else G.shape[1]
    Q = np.empty((u, u))
    for j0 in range(0, u, 512):
        j1 = min(u, j0 + 512)
        E = np.zeros((u + k, j1 - j0))
        E[np.arange(j0, j1), np.arange(j1 - j0)] = 1.0
        Q[:, j0:j1] = lu.solve(E)[:u]
    return 0.5 * (Q + Q.T)


def hat_diagonal(A: sp.csr_matrix, Q: np.ndarray) -> np.ndarray:
    """(A Q Aᵀ)_ii, in blocks of rows (A Q is n × u)."""
    n = A.shape[0]
    h = np.empty(n)
    for i0 in range(0, n, 4096):
        Ai = A[i0 : i0 + 4096]
        h[i0 : i0 + Ai.shape[0]] = np.asarray((Ai @ Q) * Ai.toarray()).sum(axis=1)
    return h


def solve(problem: Problem, max_iter: int = 50, lam0: float = 1e-3) -> Solution:
    """Levenberg–Marquardt from problem.x0 (module docstring). Converged when an accepted step is
    below 1e-4 of every parameter's σ (or below problem.tol), or χ² no longer falls (by 1e-14 of
    itself, or by 1e-6)."""
    x = problem.x0.copy()
    lin = problem.linearize(x)
    cost = float(lin.e @ lin.e)
    lam = lam0
    log = [{"iteration": 0, "chi2": cost, "lambda": lam}]
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        G = problem.constraints(x)
        # a step below 1e-4 of each parameter's own σ (from its column of A), or below tol, is nil
        col_sigma = 1.0 / np.sqrt(np.maximum(np.asarray(lin.A.multiply(lin.A).sum(axis=0)).ravel(), 1e-300))
        nil = np.maximum(problem.tol, 1e-4 * col_sigma)
        accepted = False
        first = None
        for _ in range(12):
            delta = _step(lin, G, lam)
            first = delta if first is None else first
            x_new = x + delta
            # judged with this iterate's weights (the MLPU weights move with x: seed 003 §3.8)
            trial = problem.linearize(x_new, lin.whitening)
            cost_new = float(trial.e @ trial.e)
            if np.isfinite(cost_new) and cost_new <= cost * (1 + 1e-12):
                accepted = True
                break
            lam *= 4.0
        if not accepted:
            # no step lowers χ²: at the minimum if the least damped step was nil already
            converged = first is not None and bool(np.all(np.abs(first) <= nil))
            break
        rel = (cost - cost_new) / max(cost, 1e-300)
        cost_prev = cost
        x, lin = x_new, problem.linearize(x_new)
        cost = float(lin.e @ lin.e)
        small = bool(np.all(np.abs(delta) <= nil))
        log.append({"iteration": it, "chi2": cost, "lambda": lam, "max_step": float(np.max(np.abs(delta)))})
        lam = max(lam / 3.0, 1e-12)
        # χ² falling by less than 1e-6 of its own spread is a crawl along a nearly flat direction (a
        # planar network's fold, weights that move with x): over. The spread of χ² is √(2 dof)
        # scaled by the variance factor χ²/dof; below 1e-6 absolute in any case (noise-free data).
        # (It was 1e-6 absolute alone: a 13-node MScMS-I session crawled at 2e-5 a step, 6e-7 of
        # its spread, to the iteration limit; the steps were 1 mm against a U(k=2) of 100 mm.)
        dof_now = max(lin.A.shape[0] - lin.A.shape[1], 1)
        crawl = max(1e-6, 1e-6 * cost * np.sqrt(2.0 / dof_now))
        if small or 0 <= rel < 1e-14 or 0 <= cost_prev - cost < crawl:
            converged = True
            break
    G = problem.constraints(x)
    Q = covariance(lin.A, G)
    h = np.clip(hat_diagonal(lin.A, Q), 0.0, 1.0)
    r = 1.0 - h
    defect = 0 if G is None else G.shape[1]
    n, u = lin.A.shape
    dof = n - u + defect
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(r > 1e-12, lin.e / np.sqrt(r), 0.0)
        mdb = np.where(r > 1e-12, DELTA0 / np.sqrt(r), np.inf)
    return Solution(
        x=x,
        Q=Q,
        e=lin.e,
        chi2=cost,
        dof=dof,
        s0=float(np.sqrt(cost / dof)) if dof > 0 else float("nan"),
        iterations=it,
        converged=converged,
        redundancy=r,
        w=w,
        mdb_sigma=mdb,
        datum_defect=defect,
        log=log,
    )
