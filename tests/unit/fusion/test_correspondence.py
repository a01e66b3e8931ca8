"""Epipolar correspondence (book §3.3.3): B1, B2, B3 and C5 of book_ch1-3.md §5.4."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.fusion.correspondence import View, epipolar_residual, fundamental_matrix, match_blobs
from lvmd.sensors.camera import CameraModel


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def book_c2w(omega_deg, phi_deg):
    """The convention that reproduces the book's example (book_ch1-3 §4.3.3 [D], erratum 8):
    R_c2w = Rx(−90°) Ry(ϕ) Rx(ω), optical axis along world +Y at zero angles."""
    return _rx(np.radians(-90)) @ _ry(np.radians(phi_deg)) @ _rx(np.radians(omega_deg))


C1, C2 = np.array([-1.0, -2.0, 2.0]), np.array([1.0, -1.0, 1.5])
R1, R2 = book_c2w(-30, 45), book_c2w(-30, -60)
P1, P2, P2b = np.array([-0.544, -0.077]), np.array([0.645, -0.116]), np.array([0.859, -0.248])


def test_B1_fundamental_matrix():
    F = fundamental_matrix(np.eye(3), R1.T, C1, np.eye(3), R2.T, C2)
    book = [[0.483, -1.772, -1.173], [-1.132, 0.623, -1.785], [-0.504, 0.788, -0.140]]
    np.testing.assert_allclose(F, book, atol=1e-3)


def test_B2_minimum_search_selects_P2():
    F = fundamental_matrix(np.eye(3), R1.T, C1, np.eye(3), R2.T, C2)
    d = epipolar_residual(F, P1, P2)
    d_b = epipolar_residual(F, P1, P2b)
    assert d == pytest.approx(-3.45e-5, abs=5e-4)     # book; −1.26e-4 with the rounded inputs
    assert d_b == pytest.approx(-0.371, abs=1e-3)
    assert abs(d) < abs(d_b)                          # |d_e| comparison (erratum 17)


def _view(name, C, R, pts_norm, sigma=1e-4):
    pts = np.atleast_2d(pts_norm)
    ang = np.column_stack([np.arctan2(pts[:, 1], pts[:, 0]), np.arctan2(1.0, np.hypot(pts[:, 0], pts[:, 1]))])
    cov = np.array([CameraModel(f=(1.0, 1.0), c=(0.0, 0.0), sigma_px=sigma).pixels_to_angles(p)[1] for p in pts])
    return View(name, C, R, ang, cov)


def test_B3_matching_and_triangulation_of_the_book_example():
    views = [_view("c1", C1, R1, P1), _view("c2", C2, R2, np.array([P2b, P2]))]
    (m,) = match_blobs(views, eps=1e-2)
    assert sorted(m.views) == [(0, 0), (1, 1)]        # P1 ↔ P2, not P2′
    np.testing.assert_allclose(m.x, [-0.143, 1.442, 0.544], atol=1e-3)


def _ceiling_cameras(rng, n):
    cams = []
    for k in range(n):
        a = 2 * np.pi * k / n
        C = np.array([3 * np.cos(a), 3 * np.sin(a), 3.0])
        # look at the centre of the volume: local z towards (0, 0, 1)
        z = np.array([0, 0, 1.0]) - C
        z /= np.linalg.norm(z)
        x = np.cross([0, 0, 1.0], z)
        x /= np.linalg.norm(x)
        cams.append((C, np.column_stack([x, np.cross(z, x), z])))
    return cams


def _observe(cam, cams, markers, rng, sigma_px=0.5):
    views = []
    for i, (C, R) in enumerate(cams):
        uv = cam.project((markers - C) @ R) + rng.normal(0, sigma_px, (len(markers), 2))
        order = rng.permutation(len(markers))              # blobs arrive in no particular order
        ang, cov = cam.pixels_to_angles(uv[order])
        views.append((View(f"cam{i}", C, R, ang, cov), order))
    return views


def test_C5_nearly_coincident_images_are_matched_correctly():
    """Two markers 6 cm apart, almost along camera 0's line of sight: their images are 7–14 px
    apart in every camera (8.7 px in camera 0, with 0.5 px noise), blobs arrive unordered, yet
    every marker's blobs are grouped correctly and land within 4σ of the truth."""
    rng = np.random.default_rng(5)
    cam = CameraModel()
    cams = _ceiling_cameras(rng, 4)
    C0 = cams[0][0]
    m1 = np.array([0.2, 0.1, 1.0])
    u = (m1 - C0) / np.linalg.norm(m1 - C0)
    m2 = m1 + 0.05 * u + np.array([0.0, 0.0, 0.03])        # ~8 px apart in camera 0 (16σ)
    markers = np.array([m1, m2, [-0.5, 0.4, 0.8], [0.6, -0.6, 1.3]])
    ok = 0
    for trial in range(50):
        obs = _observe(cam, cams, markers, rng)
        matches = match_blobs([v for v, _ in obs], eps=3e-3)
        for m in matches:
            ids = {int(obs[vi][1][bj]) for vi, bj in m.views}
            assert len(ids) == 1, f"trial {trial}: blobs of markers {ids} grouped together"
            if m.accepted:
                e = m.x - markers[ids.pop()]
                assert e @ np.linalg.solve(m.cov, e) < 16.0
                ok += 1
    assert ok >= 0.9 * 50 * len(markers)


def test_wrong_match_is_discarded_by_the_residual_check():
    """A blob of another marker admitted by a wide-open threshold is discarded by the residual
    checks: it ends up in no accepted match."""
    rng = np.random.default_rng(6)
    cam = CameraModel()
    cams = _ceiling_cameras(rng, 3)
    a, b = np.array([0.5, 0.0, 1.0]), np.array([-0.5, 0.3, 1.1])
    views = []
    for i, (C, R) in enumerate(cams):
        # camera 2 sees only marker b; the others see only marker a
        mk = b if i == 2 else a
        ang, cov = cam.pixels_to_angles(cam.project(((mk - C) @ R)[None]))
        views.append(View(f"c{i}", C, R, ang, cov))
    matches = match_blobs(views, eps=1.0)
    accepted = [m for m in matches if m.accepted]
    assert accepted and all((2, 0) not in m.views for m in accepted)
    np.testing.assert_allclose(accepted[0].x, a, atol=1e-6)
