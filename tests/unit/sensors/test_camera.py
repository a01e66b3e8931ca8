"""Camera pixels → (θ, φ) with Brown distortion and covariance; T-CAM-1 (book §8.8)."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.fusion.gls import ObsBatch, solve
from lvmd.geometry import rotation
from lvmd.sensors.camera import CameraModel

CAM = CameraModel(k=(-0.12, 0.03, 1e-3, -5e-4, 0.002), skew=0.3)


def _angles_of(X_local):
    return np.arctan2(X_local[..., 1], X_local[..., 0]), np.arctan2(X_local[..., 2], np.hypot(X_local[..., 0], X_local[..., 1]))


def test_round_trip_with_distortion():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-1.5, 1.5, 500), rng.uniform(-1, 1, 500), rng.uniform(2, 6, 500)])
    uv = CAM.project(X)
    ang, cov = CAM.pixels_to_angles(uv)
    th, ph = _angles_of(X)
    np.testing.assert_allclose(ang[:, 0], th, atol=1e-10)
    np.testing.assert_allclose(ang[:, 1], ph, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_covariance_is_the_numerical_jacobian_sandwich():
    uv = np.array([700.0, 250.0])
    _, cov = CAM.pixels_to_angles(uv, np.eye(2))
    h = 1e-4
    J = np.column_stack([(CAM.pixels_to_angles(uv + e)[0] - CAM.pixels_to_angles(uv - e)[0]) / (2 * h)
                         for e in (np.array([h, 0]), np.array([0, h]))])
    np.testing.assert_allclose(cov, J @ J.T, rtol=1e-6)


def test_principal_point_keeps_fusion_rows_finite():
    """σ_θ grows as the blob nears the principal point; (ρ cos φ)² σ_θ², what the rows use, does not."""
    for du in (10.0, 1.0, 1e-3):
        ang, cov = CAM.pixels_to_angles(np.array([CAM.c[0] + du, CAM.c[1]]))
        rho = 3.0
        assert np.isfinite(cov).all()
        row_var = (rho * np.cos(ang[1])) ** 2 * cov[0, 0]
        assert row_var == pytest.approx((rho * CAM.sigma_px / CAM.f[0]) ** 2, rel=0.05)


def test_T_CAM_1_stereo_covariance_matches_monte_carlo():
    """book §8.8.1/8.8.2: σ = 0.5 px per coordinate; the propagated Σ_M agrees with the scatter of
    10⁵ Monte Carlo triangulations within 5 %."""
    rng = np.random.default_rng(8)
    M = np.array([0.2, 0.1, 0.0])
    poses = [(np.array([-1.0, -3.0, 1.0]), rotation(np.radians(-80), 0.3, 0.0)),
             (np.array([1.5, -3.0, 1.2]), rotation(np.radians(-80), -0.4, 0.1))]
    n = 100_000
    b = ObsBatch.allocate(n, 0, 2, 0)
    for k, (p, R) in enumerate(poses):
        loc = R.T @ (M - p)
        assert loc[2] > 0
        uv = CAM.project(loc) + rng.normal(0, CAM.sigma_px, (n, 2))
        ang, cov = CAM.pixels_to_angles(uv)
        b.a_pos[:, k], b.a_R[:, k], b.a_val[:, k], b.a_cov[:, k], b.a_mask[:, k] = p, R, ang, cov, True
    sol = solve(b)
    assert sol.ok.all()
    mc = np.cov(sol.x.T)
    stated = sol.cov.mean(axis=0)
    np.testing.assert_allclose(np.diag(mc), np.diag(stated), rtol=0.05)
    e = sol.x - M
    nees = np.einsum("bi,bij,bj->b", e, np.linalg.inv(sol.cov), e).mean()
    assert abs(nees - 3) < 0.05
