"""A first-approximation layout from an incomplete distance matrix, for the anchor-free MScMS-I
procedures (book §5.5.2 step 8, §5.5.3 step 4).

The book starts from Priyantha et al. 2005's mobile-assisted initialisation, which it does not
describe (digest 4(e)); we use its documented substitute [REC]: the missing distances completed
by shortest paths through the measured ones (an upper bound: the graph distance), classical
(Torgerson) MDS of the completed matrix, then SMACOF (de Leeuw's majorisation with Guttman
transforms) on the measured distances only, which undoes most of the completion's distortion.
The result is defined up to a rigid motion and a reflection; `orthogonal_fit` then puts it on
reference points (the installation drawing's or the held sensors' positions).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import connected_components, shortest_path

from lvmd.calibration.stations import CalibrationError


def complete(D: np.ndarray, known: np.ndarray) -> np.ndarray:
    """The shortest-path completion of the measured distances (a CalibrationError if the graph
    of measured pairs falls apart: its pieces cannot be placed relative to each other)."""
    W = np.where(known, D, 0.0)
    n_parts, labels = connected_components(W > 0, directed=False)
    if n_parts > 1:
        sizes = np.bincount(labels)
        raise CalibrationError(
            f"the measured inter-node distances form {n_parts} separate groups (sizes {sorted(sizes.tolist())}): "
            "their relative position is unknown; add stations that link them"
        )
    return shortest_path(W, method="D", directed=False)


def classical(D: np.ndarray, dim: int) -> np.ndarray:
    """Torgerson's MDS: the top `dim` eigenvectors of B = −½ J D² J, scaled by √λ."""
    n = len(D)
    J = np.eye(n) - 1.0 / n
    B = -0.5 * J @ (D**2) @ J
    lam, V = np.linalg.eigh(B)
    order = np.argsort(lam)[::-1][:dim]
    return V[:, order] * np.sqrt(np.maximum(lam[order], 0.0))


def smacof(D: np.ndarray, W: np.ndarray, X0: np.ndarray, max_iter: int = 500, tol: float = 1e-10) -> np.ndarray:
    """Weighted SMACOF: minimise Σ w_ij (d_ij − ‖x_i − x_j‖)² by Guttman transforms
    X ← V⁺ B(X) X (de Leeuw 1977), w_ij = 0 for the pairs not measured."""
    n = len(D)
    W = np.where(np.eye(n, dtype=bool), 0.0, W)
    V = np.diag(W.sum(1)) - W
    Vp = np.linalg.pinv(V)
    X = X0.copy()
    stress = np.inf
    for _ in range(max_iter):
        dist = np.linalg.norm(X[:, None] - X[None], axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(dist > 1e-12, D / dist, 0.0)
        B = -W * ratio
        B[np.diag_indices(n)] = -B.sum(1)
        X = Vp @ B @ X
        dist = np.linalg.norm(X[:, None] - X[None], axis=2)
        new = float(np.sum(W * (D - dist) ** 2)) / 2
        if stress - new < tol * max(new, 1e-300):
            break
        stress = new
    return X


def embed(D: np.ndarray, known: np.ndarray, dim: int) -> np.ndarray:
    """(n, dim) points whose distances approximate the measured ones (module docstring)."""
    known = known & ~np.eye(len(D), dtype=bool)
    X = classical(complete(D, known), dim)
    return smacof(np.where(known, D, 0.0), known.astype(float), X)


def orthogonal_fit(X: np.ndarray, Y: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Q, t minimising Σ w_i ‖Y_i − (Q X_i + t)‖² over orthogonal Q, a reflection allowed (an MDS
    layout's handedness is arbitrary): the weighted Procrustes solution."""
    w = np.ones(len(X)) if weights is None else np.asarray(weights, float)
    cx, cy = (w @ X) / w.sum(), (w @ Y) / w.sum()
    U, _, Vt = np.linalg.svd(((Y - cy) * w[:, None]).T @ (X - cx))
    Q = U @ Vt
    return Q, cy - Q @ cx
