"""Points from distances, through the adjustment core (lvmd.calibration.adjust): the one problem
behind the MScMS-I procedures (book §5.5).

Unknowns: n points in `dim` = 2 or 3 dimensions. Each row is a distance d ± σ between an unknown
point and either another unknown point or a fixed one:
    e = (d − ‖X_a − P_b‖) / σ,   ∂‖X_a − P_b‖/∂X_a = uᵀ,  ∂/∂X_b = −uᵀ,  u = (X_a − P_b)/‖X_a − P_b‖.
That is book eq. 5.5 (fixed references: procedure 1 and every local solve), 5.11 (unknown pairs:
procedure 2) and 5.14 (the same in 2-D: procedure 3), each weighted by its own σ (GLS, book
§8.5; with equal σ the book's unweighted FF). A layout without fixed points is free to move: its
datum is then the inner constraints (book §8.5's free network; seed 003 §3.7), the minimum-norm
change from the start — a translation and a rotation, 3 + 3 in 3-D, 2 + 1 in 2-D.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from lvmd.calibration.adjust import Linearized, Problem, Solution, solve

TOL_M = 1e-6  # 1 µm: far below the nodes’ mm-level σ; the z-fold of a planar ceiling crawls below it


@dataclass
class Rows:
    """Distance rows: point a (unknown) to b (unknown if < n, else fixed[b − n])."""

    a: np.ndarray  # (m,) int
    b: np.ndarray  # (m,) int
    d: np.ndarray  # (m,) m
    sigma: np.ndarray  # (m,) m


def inner_constraints(X: np.ndarray) -> np.ndarray:
    """(n·dim, k): a common translation and an infinitesimal rotation about the centroid."""
    n, dim = X.shape
    v = X - X.mean(0)
    if dim == 2:
        G = np.zeros((n, 2, 3))
        G[:, 0, 0] = G[:, 1, 1] = 1.0
        G[:, 0, 2], G[:, 1, 2] = -v[:, 1], v[:, 0]
        return G.reshape(n * 2, 3)
    G = np.zeros((n, 3, 6))
    G[:, :, :3] = np.eye(3)
    # θ × v for θ = e_x, e_y, e_z
    G[:, 1, 3], G[:, 2, 3] = -v[:, 2], v[:, 1]
    G[:, 0, 4], G[:, 2, 4] = v[:, 2], -v[:, 0]
    G[:, 0, 5], G[:, 1, 5] = -v[:, 1], v[:, 0]
    return G.reshape(n * 3, 6)


#: Eigenpairs of the averaged distances' Σ below this share of its largest are dropped. Σ is
#: first order (J Q Jᵀ): 1e-10 drops what is exact to first order, the generalised Gauss–Markov
#: model's pseudo-inverse.
PSEUDO_INVERSE_RTOL = 1e-10
#: The same for procedure 3's 2-D distances (issue 34 item 3). A distance's neglected second-order
#: term, σ_C²/(2d) ≈ 1–5 µm for local positions at σ_C ≈ 2–3 mm and d ≈ 1–4 m, is ≈ 1e-3 of the
#: largest σ (≈ 3 mm), so a combination that Σ says is known better than that is not: kept, such
#: combinations weighed up to 10⁵× their truth and procedure 3 crawled for 100 iterations in 3 of
#: 5 16-node sessions (s0 1.5–2.3, ε 4.8–7.1 mm); at 1e-6 it converged in 3–6 in all 5, s0
#: 0.99–1.26, ε lower in each (3.0–4.0 mm), and its mean ε fell for every topology of
#: scripts/mscms1_procedures.py. Procedure 2's 3-D distances keep 1e-10: their small eigenpairs are
#: where the coplanar nodes' heights are seen (to second order), and at 1e-6 its mean ε rose from
#: 17.9 to 24.7 mm (16 nodes) and from 15.2 to 25.1 mm (20).
PSEUDO_INVERSE_RTOL_2D = 1e-6


def _whitening(rows: Rows, cov: np.ndarray | None, rtol: float = PSEUDO_INVERSE_RTOL) -> np.ndarray | None:
    """T with Tᵀ T = Σ⁺ on Σ's range: rows = Λ_r^(−½) V_rᵀ of Σ's eigenpairs above rtol·λ_max.
    A singular Σ (more averaged distances than the local positions they come from have dof) says
    some combinations of the rows are exact to first order; they carry no information beyond the
    others and are dropped (the generalised Gauss–Markov model's pseudo-inverse); with
    PSEUDO_INVERSE_RTOL_2D, so are those known only to first order better than its second-order term."""
    if cov is None:
        return None
    lam, V = np.linalg.eigh(cov)
    keep = lam > rtol * lam.max()
    return (V[:, keep] / np.sqrt(lam[keep])).T


def raw(x: np.ndarray, n: int, dim: int, rows: Rows, fixed: np.ndarray | None) -> tuple[np.ndarray, sp.csr_matrix]:
    """The rows' residuals d − ‖X_a − P_b‖ and the Jacobian of the predictions (unweighted)."""
    F = np.zeros((0, dim)) if fixed is None else np.asarray(fixed, float).reshape(-1, dim)
    a, b = rows.a, rows.b
    to_unknown = b < n
    m = len(a)
    X = x.reshape(n, dim)
    Pb = np.where(to_unknown[:, None], X[np.minimum(b, n - 1)], F[np.maximum(b - n, 0)] if len(F) else 0.0)
    v = X[a] - Pb
    dist = np.linalg.norm(v, axis=1)
    u = v / np.maximum(dist, 1e-12)[:, None]
    r_idx = np.repeat(np.arange(m), dim)
    c_a = (a[:, None] * dim + np.arange(dim)).ravel()
    r_u = np.repeat(np.nonzero(to_unknown)[0], dim)
    c_b = (b[to_unknown][:, None] * dim + np.arange(dim)).ravel()
    data = np.concatenate([u.ravel(), -u[to_unknown].ravel()])
    J = sp.csr_matrix((data, (np.concatenate([r_idx, r_u]), np.concatenate([c_a, c_b]))), shape=(m, n * dim))
    return rows.d - dist, J


def problem(
    X0: np.ndarray, rows: Rows, fixed: np.ndarray | None = None, free: bool = False, cov: np.ndarray | None = None
) -> Problem:
    """The Problem for adjust.solve (module docstring); `free`: inner constraints at each iterate;
    `cov`: the rows' full covariance (m × m) when they are correlated, instead of their σ."""
    n, dim = X0.shape
    T = _whitening(rows, cov, PSEUDO_INVERSE_RTOL_2D if dim == 2 else PSEUDO_INVERSE_RTOL)

    def linearize(x: np.ndarray, whitening=None) -> Linearized:
        r, J = raw(x, n, dim, rows, fixed)
        if T is None:
            W = sp.diags(1.0 / rows.sigma)
            return Linearized(r / rows.sigma, (W @ J).tocsr())
        return Linearized(T @ r, sp.csr_matrix(T @ J.toarray()))

    def constraints(x: np.ndarray) -> np.ndarray | None:
        return inner_constraints(x.reshape(n, dim)) if free else None

    return Problem(np.asarray(X0, float).ravel().copy(), linearize, constraints, np.full(n * dim, TOL_M))


def adjust(
    X0: np.ndarray,
    rows: Rows,
    fixed: np.ndarray | None = None,
    free: bool = False,
    max_iter: int = 100,
    cov: np.ndarray | None = None,
) -> Solution:
    """adjust.solve of `problem`: the points (sol.x.reshape(n, dim)), their covariance, the w-tests
    (per row when the rows are uncorrelated; see `row_tests` when they are not)."""
    return solve(problem(X0, rows, fixed, free, cov), max_iter=max_iter)


def row_tests(sol: Solution, X0: np.ndarray, rows: Rows, fixed: np.ndarray | None, cov: np.ndarray):
    """Per row of correlated rows: the residual v, its standardised value w = v/√(Q_v)_ii and the
    redundancy number (Q_v)_ii/Σ_ii, with Q_v = Σ − J Q_x Jᵀ (Baarda's w-test for a full Σ)."""
    n, dim = X0.shape
    v, J = raw(sol.x, n, dim, rows, fixed)
    Jd = J.toarray()
    qv = np.diag(cov) - np.einsum("ij,jk,ik->i", Jd, sol.Q, Jd)
    qv = np.maximum(qv, 1e-30)
    return v, v / np.sqrt(qv), qv / np.diag(cov)


def multilaterate(refs: np.ndarray, d: np.ndarray, facing: np.ndarray | None = None) -> np.ndarray:
    """A start for one point from ≥ 3 distances to fixed 3-D references: the linearised spheres
    (differences to the first, least squares) give the point in the references' span; when the
    references are coplanar (the MScMS-I artefact, a floor of placements) the point's offset from
    their plane is ±√(d² − r²), and the sign is the side `facing` (a unit vector) points to —
    book §5.5.2 [D]: the half-space the nodes face. Without `facing` the + side of the plane's
    normal as the SVD returns it."""
    refs, d = np.asarray(refs, float), np.asarray(d, float)
    c = refs.mean(0)
    _, s, Vt = np.linalg.svd(refs - c)
    planar = len(refs) < 4 or s[2] < 1e-6 * max(s[0], 1e-12)
    A = 2.0 * (refs[1:] - refs[0])
    y = np.sum(refs[1:] ** 2, 1) - np.sum(refs[0] ** 2) - d[1:] ** 2 + d[0] ** 2
    if not planar:
        return np.linalg.lstsq(A, y, rcond=None)[0]
    basis = Vt[:2]  # the plane's directions: solve there, then step off the plane
    q = np.linalg.lstsq(A @ basis.T, y - A @ c, rcond=None)[0]
    p = c + basis.T @ q
    normal = Vt[2]
    if facing is not None and float(normal @ facing) < 0:
        normal = -normal
    r2 = np.mean(d**2 - np.sum((refs - p) ** 2, 1))
    return p + normal * np.sqrt(max(r2, 0.0))
