"""Probe pivoting and the sphere fit (lvmd.calibration.pivot): the tip back from noisy poses within
its covariance (NEES over 300 sessions ~ χ²(6)), and a sphere's centre and radius."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.calibration.pivot import pivot, sphere_fit
from lvmd.geometry import rotation


def test_pivoting_recovers_the_tip_within_its_covariance():
    rng = np.random.default_rng(2)
    tip, centre = np.array([0.01, -0.02, -0.25]), np.array([2.0, 1.0, 0.9])
    nees = []
    for _ in range(300):
        R = np.array([rotation(*rng.uniform([-0.6, -0.6, -np.pi], [0.6, 0.6, np.pi])) for _ in range(12)])
        X = centre - R @ tip + rng.normal(0, 1e-4, (12, 3))
        res = pivot(R, X, np.broadcast_to(np.eye(3) * 1e-8, (12, 3, 3)))
        e = np.concatenate([res.tip - tip, res.centre - centre])
        nees.append(float(e @ np.linalg.solve(res.cov, e)))
    assert abs(np.mean(nees) - 6) < 3 * np.sqrt(12 / 300), np.mean(nees)


def test_pivoting_about_one_axis_only_is_refused():
    R = np.array([rotation(0, 0, k) for k in np.linspace(0, 2, 8)])
    with pytest.raises(ValueError, match="more than one axis"):
        pivot(R, np.zeros((8, 3)))


def test_the_sphere_fit_finds_centre_and_radius():
    rng = np.random.default_rng(3)
    c, r = np.array([1.0, 2.0, 0.5]), 0.3
    d = rng.normal(size=(40, 3))
    d[:, 2] = np.abs(d[:, 2])  # a hemisphere, as a pivoting probe sweeps
    P = c + r * d / np.linalg.norm(d, axis=1)[:, None] + rng.normal(0, 1e-5, (40, 3))
    res = sphere_fit(P, 1e-5)
    assert np.linalg.norm(res.centre - c) < 5 * np.sqrt(np.trace(res.cov[:3, :3]))
    assert abs(res.tip[0] - r) < 5 * np.sqrt(res.cov[3, 3])
    assert res.chi2 / res.dof < 2
