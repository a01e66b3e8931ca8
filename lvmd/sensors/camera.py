"""IR camera pixels ↔ (θ, φ) with intrinsics and Brown distortion, covariance propagated.

Camera frame (DESIGN.md §7): z is the optical axis into the scene, x and y are parallel to the
image's u and v axes. Pinhole with skew (book eqs. 3.11–3.14, seed 001 eq. 33):
    u = c_u + f_u·x_d + s·y_d,   v = c_v + f_v·y_d
with the distorted normalised coordinates (Brown–Conrady; k = [k1, k2, p1, p2, k3]):
    r² = x² + y²,  radial = 1 + k1 r² + k2 r⁴ + k3 r⁶
    x_d = x·radial + 2 p1 x y + p2 (r² + 2x²)
    y_d = y·radial + p1 (r² + 2y²) + 2 p2 x y
of x = X/Z, y = Y/Z. The direction (x, y, 1) gives θ = atan2(y, x), φ = atan2(1, √(x²+y²)) (DESIGN
§4: the principal point is at φ = 90°). Σ_θφ = J Σ_uv Jᵀ through the chain pixels → distorted →
undistorted → angles; near the principal point σ_θ grows as 1/r while (ρ cos φ)·σ_θ, what the
fusion rows use, stays finite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Up to this many pixels per call, `pixels_to_angles` works in plain floats (one camera report).
SCALAR_MAX = 8


@dataclass
class CameraModel:
    size: tuple[int, int] = (1024, 768)
    f: tuple[float, float] = (1236.0, 1236.0)
    c: tuple[float, float] = (512.0, 384.0)
    skew: float = 0.0
    k: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    sigma_px: float = 0.5
    _undistort_iter: int = field(default=20, repr=False)

    @classmethod
    def from_params(cls, p: dict) -> CameraModel:
        """From a site file's `camera = {…}` table (DESIGN.md §7)."""
        return cls(
            size=tuple(p.get("size", (1024, 768))),
            f=tuple(p["f"]),
            c=tuple(p["c"]),
            skew=float(p.get("skew", 0.0)),
            k=tuple(p.get("k", (0.0,) * 5)),
            sigma_px=float(p.get("sigma_px", 0.5)),
        )

    # --- forward -------------------------------------------------------------------------------
    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = self.k
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd

    def distortion_jacobian(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """∂(x_d, y_d)/∂(x, y), (…, 2, 2)."""
        k1, k2, p1, p2, k3 = self.k
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        dradial = k1 + 2 * k2 * r2 + 3 * k3 * r2**2  # ∂radial/∂(r²)
        J = np.empty((*np.shape(x), 2, 2))
        J[..., 0, 0] = radial + x * dradial * 2 * x + 2 * p1 * y + 6 * p2 * x
        J[..., 0, 1] = x * dradial * 2 * y + 2 * p1 * x + 2 * p2 * y
        J[..., 1, 0] = y * dradial * 2 * x + 2 * p1 * x + 2 * p2 * y
        J[..., 1, 1] = radial + y * dradial * 2 * y + 6 * p1 * y + 2 * p2 * x
        return J

    def project(self, X_local: np.ndarray) -> np.ndarray:
        """Pixels (…, 2) of points in the camera frame (Z > 0)."""
        X_local = np.asarray(X_local, float)
        if X_local.ndim == 2 and len(X_local) <= SCALAR_MAX:
            return np.array([self.project_point(*p) for p in X_local.tolist()]).reshape(-1, 2)
        x, y = X_local[..., 0] / X_local[..., 2], X_local[..., 1] / X_local[..., 2]
        xd, yd = self.distort(x, y)
        return np.stack([self.c[0] + self.f[0] * xd + self.skew * yd, self.c[1] + self.f[1] * yd], axis=-1)

    def project_point(self, X: float, Y: float, Z: float) -> tuple[float, float]:
        """`project` of one point in plain floats (the simulators project a camera's few markers
        100 times a second; tests check it equals the array path)."""
        k1, k2, p1, p2, k3 = self.k
        x, y = X / Z, Y / Z
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return self.c[0] + self.f[0] * xd + self.skew * yd, self.c[1] + self.f[1] * yd

    # --- inverse -------------------------------------------------------------------------------
    def undistort(self, xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Solve distort(x, y) = (x_d, y_d) by Newton's method from (x_d, y_d)."""
        x, y = np.array(xd, float), np.array(yd, float)
        if not any(self.k):
            return x, y  # no distortion: nothing to solve
        for _ in range(self._undistort_iter):
            fx, fy = self.distort(x, y)
            ex, ey = fx - xd, fy - yd
            J = self.distortion_jacobian(x, y)
            det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
            dx = (J[..., 1, 1] * ex - J[..., 0, 1] * ey) / det
            dy = (-J[..., 1, 0] * ex + J[..., 0, 0] * ey) / det
            x, y = x - dx, y - dy
            if np.all(np.abs(dx) + np.abs(dy) < 1e-15):
                break
        return x, y

    def pixels_to_angles(self, uv: np.ndarray, cov_uv: np.ndarray | None = None):
        """(θ, φ) (…, 2) and their covariance (…, 2, 2) from pixels and the pixel covariance
        (default σ_px² I, book §8.8.1: 0.5 px per coordinate, no u–v covariance)."""
        uv = np.asarray(uv, float)
        if cov_uv is None:
            cov_uv = np.eye(2) * self.sigma_px**2
        if uv.ndim == 2 and len(uv) <= SCALAR_MAX and np.shape(cov_uv) == (2, 2):
            return self._pixels_to_angles_scalar(uv, np.asarray(cov_uv, float))
        yd = (uv[..., 1] - self.c[1]) / self.f[1]
        xd = (uv[..., 0] - self.c[0] - self.skew * yd) / self.f[0]
        x, y = self.undistort(xd, yd)
        r2 = np.maximum(x * x + y * y, 1e-300)
        r = np.sqrt(r2)
        theta = np.arctan2(y, x)
        phi = np.arctan2(1.0, r)
        # chain rule: angles ← undistorted ← distorted ← pixels
        A = np.empty((*np.shape(x), 2, 2))
        A[..., 0, 0], A[..., 0, 1] = -y / r2, x / r2  # ∂θ/∂(x, y)
        A[..., 1, 0], A[..., 1, 1] = -x / (r * (1 + r2)), -y / (r * (1 + r2))  # ∂φ/∂(x, y)
        # ∂(x, y)/∂(x_d, y_d); the identity without distortion
        D = np.linalg.inv(self.distortion_jacobian(x, y)) if any(self.k) else np.eye(2)
        K = np.zeros((*np.shape(x), 2, 2))  # ∂(x_d, y_d)/∂(u, v)
        K[..., 0, 0] = 1.0 / self.f[0]
        K[..., 0, 1] = -self.skew / (self.f[0] * self.f[1])
        K[..., 1, 1] = 1.0 / self.f[1]
        J = A @ D @ K
        cov = J @ cov_uv @ np.swapaxes(J, -1, -2)
        return np.stack([theta, phi], axis=-1), cov

    def _pixels_to_angles_scalar(self, uv: np.ndarray, cov_uv: np.ndarray):
        """`pixels_to_angles` for the few blobs of one camera report, in plain floats: the same
        equations (Newton's undistortion, the chain rule of the covariance) without numpy's
        per-call cost on arrays of 1–4 (≈ 600 → ≈ 100 µs a report; tests check it equals the
        array path to 1e-12)."""
        (fu, fv), (cu, cv), s = self.f, self.c, self.skew
        a, b_, d = float(cov_uv[0, 0]), float(cov_uv[0, 1]), float(cov_uv[1, 1])
        c_ = float(cov_uv[1, 0])
        angles, covs = [], []
        for u, v in uv.tolist():
            yd = (v - cv) / fv
            xd = (u - cu - s * yd) / fu
            x, y, (j00, j01, j10, j11) = self._undistort_scalar(xd, yd)
            r2 = max(x * x + y * y, 1e-300)
            r = math.sqrt(r2)
            angles.append((math.atan2(y, x), math.atan2(1.0, r)))
            # J = A · D · K: A = ∂(θ, φ)/∂(x, y), D = (∂(x_d, y_d)/∂(x, y))⁻¹, K = ∂(x_d, y_d)/∂(u, v)
            a00, a01 = -y / r2, x / r2
            a10, a11 = -x / (r * (1 + r2)), -y / (r * (1 + r2))
            det = j00 * j11 - j01 * j10
            d00, d01, d10, d11 = j11 / det, -j01 / det, -j10 / det, j00 / det
            k00, k01, k11 = 1.0 / fu, -s / (fu * fv), 1.0 / fv
            m00, m01 = a00 * d00 + a01 * d10, a00 * d01 + a01 * d11
            m10, m11 = a10 * d00 + a11 * d10, a10 * d01 + a11 * d11
            g00, g01 = m00 * k00, m00 * k01 + m01 * k11
            g10, g11 = m10 * k00, m10 * k01 + m11 * k11
            # J Σ Jᵀ
            t00, t01 = g00 * a + g01 * c_, g00 * b_ + g01 * d
            t10, t11 = g10 * a + g11 * c_, g10 * b_ + g11 * d
            covs.append(
                ((t00 * g00 + t01 * g01, t00 * g10 + t01 * g11), (t10 * g00 + t11 * g01, t10 * g10 + t11 * g11))
            )
        return np.array(angles), np.array(covs)

    def _undistort_scalar(self, xd: float, yd: float) -> tuple[float, float, tuple[float, float, float, float]]:
        """`undistort` of one point, and ∂(x_d, y_d)/∂(x, y) at the solution (row-major)."""
        if not any(self.k):
            return xd, yd, (1.0, 0.0, 0.0, 1.0)
        k1, k2, p1, p2, k3 = self.k
        x, y, done = xd, yd, False
        for it in range(self._undistort_iter + 1):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            dradial = k1 + 2 * k2 * r2 + 3 * k3 * r2 * r2
            j00 = radial + x * dradial * 2 * x + 2 * p1 * y + 6 * p2 * x
            j01 = x * dradial * 2 * y + 2 * p1 * x + 2 * p2 * y
            j10 = y * dradial * 2 * x + 2 * p1 * x + 2 * p2 * y
            j11 = radial + y * dradial * 2 * y + 6 * p1 * y + 2 * p2 * x
            if done or it == self._undistort_iter:
                break  # the Jacobian at the solution, for the covariance
            ex = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            ey = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            det = j00 * j11 - j01 * j10
            dx = (j11 * ex - j01 * ey) / det
            dy = (-j10 * ex + j00 * ey) / det
            x, y = x - dx, y - dy
            done = abs(dx) + abs(dy) < 1e-15
        return x, y, (j00, j01, j10, j11)

    def in_view(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv)
        return (uv[..., 0] >= 0) & (uv[..., 0] < self.size[0]) & (uv[..., 1] >= 0) & (uv[..., 1] < self.size[1])
