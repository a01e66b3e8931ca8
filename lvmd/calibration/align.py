"""`lvmd align`: a weighted 6- or 7-parameter Helmert transformation Y ≈ s R X + t between the same
points in two frames, with its covariance, and a robust variant (issue 12 item 3) — to bring a
calibration done in a free datum, or any result, into a reference frame.

Each point i has covariances Σ_Xi and Σ_Yi (its lvm.point/1 `cov`); its residual
r_i = Y_i − (s R X_i + t) has Σ_i = Σ_Yi + s² R Σ_Xi Rᵀ (the law of propagation of uncertainty for
both inputs), re-evaluated at each iterate. Start: Umeyama's closed form (unweighted); then
Gauss–Newton on (t, ω, φ, κ[, ln s]) with R = R(ω, φ, κ) · R0. Covariance: (Jᵀ W J)⁻¹. Robust:
points whose Mahalanobis residual exceeds χ²₃ at 99.9 % (16.27) are set aside and the fit
repeated, judging them against the new fit, until the set is stable.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lvmd.distributions import chi2_ppf
from lvmd.fusion.rigid import axes
from lvmd.geometry import angles_of, rotation

OUTLIER_CHI2_3 = float(chi2_ppf(0.999, 3))


@dataclass
class Helmert:
    R: np.ndarray
    t: np.ndarray
    s: float
    cov: np.ndarray  # (6 or 7): t, rotation vector about the fitted R (rad), [ln s]
    chi2: float
    dof: int
    residuals: np.ndarray  # (N,) Mahalanobis² of each point
    outliers: list[int] = field(default_factory=list)

    def apply(self, X: np.ndarray) -> np.ndarray:
        return self.s * (np.asarray(X) @ self.R.T) + self.t

    def to_dict(self) -> dict:
        return {
            "schema": "lvm.helmert/1",
            "rotation": [float(v) for v in angles_of(self.R)],
            "R": self.R.tolist(),
            "t": [float(v) for v in self.t],
            "scale": self.s,
            "cov": self.cov.tolist(),
            "cov_order": ["tx", "ty", "tz", "rx", "ry", "rz"] + (["ln_s"] if self.cov.shape[0] == 7 else []),
            "chi2": self.chi2,
            "dof": self.dof,
            "s0": float(np.sqrt(self.chi2 / self.dof)) if self.dof > 0 else None,
            "outliers": self.outliers,
            "residual_chi2": [round(float(v), 4) for v in self.residuals],
        }


def umeyama(X: np.ndarray, Y: np.ndarray, scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Closed-form R, t, s minimising Σ‖Y − (s R X + t)‖² (Umeyama 1991)."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    U, S, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (np.sum(Xc**2) / len(X))) if scale else 1.0
    return R, my - s * R @ mx, s


def _fit(X, Y, SX, SY, use, scale: bool, iterations: int = 20):
    R, t, s = umeyama(X[use], Y[use], scale)
    n_p = 7 if scale else 6
    for _ in range(iterations):
        Sig = SY + s * s * np.einsum("ij,njk,lk->nil", R, SX, R)
        W = np.linalg.inv(Sig[use])
        RX = s * X[use] @ R.T
        r = Y[use] - (RX + t)
        J = np.zeros((use.sum(), 3, n_p))
        J[:, :, :3] = np.eye(3)
        # ∂(exp([δ]×) R X)/∂δ = −[R X]× ; the scale as ln s: ∂/∂ln s = s R X
        J[:, 0, 4], J[:, 0, 5] = RX[:, 2], -RX[:, 1]
        J[:, 1, 3], J[:, 1, 5] = -RX[:, 2], RX[:, 0]
        J[:, 2, 3], J[:, 2, 4] = RX[:, 1], -RX[:, 0]
        if scale:
            J[:, :, 6] = RX
        N = np.einsum("nij,njk,nkl->il", np.swapaxes(J, 1, 2), W, J)
        g = np.einsum("nji,njk,nk->i", J, W, r)
        d = np.linalg.solve(N, g)
        t = t + d[:3]
        dR = rotation(*_small(d[3:6]))
        R = dR @ R
        if scale:
            s *= float(np.exp(d[6]))
        if np.max(np.abs(d)) < 1e-13:
            break
    Sig = SY + s * s * np.einsum("ij,njk,lk->nil", R, SX, R)
    r = Y - (s * X @ R.T + t)
    m2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(Sig), r)
    return R, t, s, np.linalg.inv(N), float(m2[use].sum()), m2


def _small(v: np.ndarray) -> np.ndarray:
    """Euler angles of the rotation exp([v]×) (v small: the step of a rotation vector)."""
    th = float(np.linalg.norm(v))
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    R = np.eye(3) + (np.sin(th) / th if th else 1.0) * K + ((1 - np.cos(th)) / th**2 if th else 0.5) * K @ K
    return angles_of(R)


def helmert(
    X: np.ndarray,
    Y: np.ndarray,
    SX: np.ndarray | None = None,
    SY: np.ndarray | None = None,
    scale: bool = False,
    robust: bool = False,
) -> Helmert:
    """The fit of Y ≈ s R X + t (module docstring); SX, SY (N, 3, 3), default 1 mm² isotropic."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    n = len(X)
    need = 3
    if n < need:
        raise ValueError(f"a Helmert fit needs at least {need} common points, got {n}")
    SX = np.broadcast_to(np.eye(3) * 1e-6, (n, 3, 3)) if SX is None else np.asarray(SX, float)
    SY = np.broadcast_to(np.eye(3) * 1e-6, (n, 3, 3)) if SY is None else np.asarray(SY, float)
    use = np.ones(n, bool)
    R, t, s, cov, chi2, m2 = _fit(X, Y, SX, SY, use, scale)
    if robust:
        for _ in range(10):
            new = m2 <= OUTLIER_CHI2_3
            if new.sum() < need or np.array_equal(new, use):
                break
            use = new
            R, t, s, cov, chi2, m2 = _fit(X, Y, SX, SY, use, scale)
    dof = 3 * int(use.sum()) - (7 if scale else 6)
    return Helmert(R, t, s, cov, chi2, dof, m2, [int(i) for i in np.nonzero(~use)[0]])


def transform_pose(h: Helmert, position: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A sensor pose in the reference frame: X0' = s R X0 + t, R_s' = R R_s."""
    return h.apply(position), angles_of(h.R @ rotation(*angles))


def transform_pose_cov(h: Helmert, pose_cov: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """The pose covariance carried into the reference frame (the transformation's own uncertainty,
    common to every sensor, is in the transformation's covariance, not added here)."""
    n = pose_cov.shape[0]
    J = np.zeros((n, n))
    J[:3, :3] = h.s * h.R
    if n == 6:
        # a small rotation of the sensor, δ in global axes = W(α) δα, is rotated by R:
        # δα' = W(α')⁻¹ R W(α) δα
        new = angles_of(h.R @ rotation(*angles))
        J[3:, 3:] = np.linalg.solve(axes(new), h.R @ axes(angles))
    return J @ pose_cov @ J.T
