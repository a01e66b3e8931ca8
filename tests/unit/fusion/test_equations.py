"""Issue 15 item 1: one observation model (lvmd.fusion.equations), checked against numeric
differences of the measurement functions themselves, not against a second copy of it.

For each kind the predicted measurement h(X) (or h(R) for tilt) is computed here from its
definition (DESIGN.md §4 angles, seed 000 eqs. 14–27), then:
- the rows' Jacobian C must equal ∂h/∂X by central differences;
- the rows' covariance must equal J Σ Jᵀ with J the numeric derivative of the rows with respect to
  the observed values at fixed X (the MLPU, seed 000 eqs. 30–35);
- the batched System's cost gradient must equal −2 × its g (H, g are its normal equations).
"""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.fusion.equations import (
    ObsBatch,
    System,
    angle_normals,
    observation_rows,
    tilt_of,
    tilt_rows,
)
from lvmd.geometry import rotation

RNG = np.random.default_rng(1507)
H = 1e-6  # central-difference step (m, rad); truncation error O(H²) ≈ 1e-12 relative


def _num_jac(f, x, h=H):
    x = np.asarray(x, float)
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e.flat[k] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, -1)


def _pose():
    return RNG.uniform(-4, 4, 3), rotation(*RNG.uniform(-np.pi, np.pi, 3))


def _local_angles(X, X0, R):
    """(θ, φ) of X seen from a sensor at X0 with local-to-global R (DESIGN.md §4)."""
    x = R.T @ (X - X0)
    return np.array([np.arctan2(x[1], x[0]), np.arcsin(x[2] / np.linalg.norm(x))])


def _spd(n):
    A = RNG.normal(size=(n, n))
    return (A @ A.T + n * np.eye(n)) * 1e-8


CASES = 40


@pytest.mark.parametrize("kind", ["distance", "angles", "hybrid"])
def test_the_rows_jacobian_is_the_derivative_of_the_measurement(kind):
    for _ in range(CASES):
        X0, R = _pose()
        X = X0 + RNG.uniform(0.5, 6, 3) * RNG.choice([-1, 1], 3)
        if kind == "distance":
            def h(Y):
                return np.array([np.linalg.norm(Y - X0)])
        elif kind == "angles":
            # the rows are n(θ̂, φ̂)·Rᵀ(X − X0): at the true angles their derivative is C
            th, ph = _local_angles(X, X0, R)

            def h(Y):
                return angle_normals(th, ph) @ (R.T @ (Y - X0))
        else:
            def h(Y):
                return R.T @ Y
        val = {"distance": lambda: np.array([np.linalg.norm(X - X0)]),
               "angles": lambda: _local_angles(X, X0, R),
               "hybrid": lambda: np.array([np.linalg.norm(X - X0), *_local_angles(X, X0, R)])}[kind]()
        cov = _spd(len(val))
        r, C, S = observation_rows(kind, val, cov, X0, R, X)
        np.testing.assert_allclose(C, _num_jac(h, X), rtol=1e-6, atol=1e-8)
        assert np.allclose(r, 0, atol=1e-9), r     # exact observations: zero residual
        assert S.shape == (len(r), len(r)) and np.allclose(S, S.T)


@pytest.mark.parametrize("kind", ["distance", "angles", "hybrid"])
def test_the_rows_covariance_is_the_propagated_observation_covariance(kind):
    for _ in range(CASES):
        X0, R = _pose()
        X = X0 + RNG.uniform(0.5, 6, 3) * RNG.choice([-1, 1], 3)
        n = {"distance": 1, "angles": 2, "hybrid": 3}[kind]
        full = np.array([np.linalg.norm(X - X0), *_local_angles(X, X0, R)])
        val = {"distance": full[:1], "angles": full[1:] + RNG.normal(0, 1e-3, 2), "hybrid": full}[kind]
        cov = _spd(n)

        def rows(v):
            r, _, _ = observation_rows(kind, v, cov, X0, R, X)
            return r
        J = _num_jac(rows, val)
        _, _, S = observation_rows(kind, val, cov, X0, R, X)
        want = J @ cov @ J.T
        np.testing.assert_allclose(S, want + (1e-24 * np.eye(2) if kind == "angles" else 0), rtol=1e-5,
                                   atol=1e-6 * np.abs(want).max())


def test_tilt_rows_are_the_derivative_of_the_inclination():
    for _ in range(CASES):
        R = rotation(RNG.uniform(-1.2, 1.2), RNG.uniform(-1.2, 1.2), RNG.uniform(-3, 3))
        val = tilt_of(R) + RNG.normal(0, 1e-3, 2)
        r, Jd = tilt_rows(val, R)
        np.testing.assert_allclose(r, val - tilt_of(R), atol=1e-15)

        def h(delta):
            from scipy.spatial.transform import Rotation
            return tilt_of(R @ Rotation.from_rotvec(delta).as_matrix())
        np.testing.assert_allclose(Jd, -_num_jac(h, np.zeros(3)), rtol=1e-5, atol=1e-8)


def test_tilt_of_a_level_sensor_is_zero_and_follows_roll_and_pitch():
    from scipy.spatial.transform import Rotation
    assert np.allclose(tilt_of(np.eye(3)), 0)
    # a sensor rolled by +a about its x axis reads roll = a; pitched by +b about y reads pitch = b
    a, b = 0.3, -0.2
    assert np.allclose(tilt_of(Rotation.from_euler("x", a).as_matrix()), [a, 0])
    assert np.allclose(tilt_of(Rotation.from_euler("y", b).as_matrix()), [0, b])


def test_the_systems_gradient_is_the_derivative_of_its_cost():
    """System.normal's g against the numeric gradient of System.cost (angular weights held fixed)."""
    B, Nd, Na, Nh = 5, 3, 2, 2
    b = ObsBatch.allocate(B, Nd, Na, Nh)
    X = RNG.uniform(-1, 1, (B, 3))
    for i in range(B):
        for k in range(Nd):
            X0, _ = _pose()
            b.d_pos[i, k], b.d_val[i, k], b.d_var[i, k] = X0, np.linalg.norm(X[i] - X0) + 0.01, 1e-6
            b.d_mask[i, k] = True
        for k in range(Na):
            X0, R = _pose()
            b.a_pos[i, k], b.a_R[i, k] = X0, R
            b.a_val[i, k] = _local_angles(X[i], X0, R) + 1e-3
            b.a_cov[i, k], b.a_mask[i, k] = _spd(2), True
        for k in range(Nh):
            X0, R = _pose()
            b.h_pos[i, k], b.h_R[i, k] = X0, R
            b.h_val[i, k] = [np.linalg.norm(X[i] - X0) + 0.01, *_local_angles(X[i], X0, R)]
            b.h_cov[i, k], b.h_mask[i, k] = _spd(3) * 1e-2, True
    sysm = System(b)
    aW = sysm.angle_weights(X)
    Hm, g, cost, _ = sysm.normal(X, aW)
    np.testing.assert_allclose(cost, sysm.cost(X, aW), rtol=1e-12)
    for i in range(B):
        def c(x, i=i):
            Y = X.copy()
            Y[i] = x
            return sysm.cost(Y, aW)[i]
        num = _num_jac(c, X[i], h=1e-7)
        np.testing.assert_allclose(-2 * g[i], num, rtol=1e-4, atol=1e-6 * np.abs(num).max())
        assert np.all(np.linalg.eigvalsh(Hm[i]) > 0)
