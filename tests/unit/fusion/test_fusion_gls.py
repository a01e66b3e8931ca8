"""Cooperative GLS (seed 000 §4.2): honest covariance for every sensor mix, agreement with an
independent Cramér–Rao bound, exactness at every azimuth and elevation, degenerate geometry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from lvmd.fusion.gls import ObsBatch, solve
from lvmd.geometry import rotation
from sims.networks import observe, random_sensors

NETWORKS = {
    "hybrid-only": [("hybrid", 3)],
    "angles-only": [("angles", 5)],
    "distances-only": [("distance", 6)],
    "mixed": [("hybrid", 1), ("angles", 3), ("distance", 4)],
}
SIG_D, SIG_A = (5e-4, 2.5e-6), 5e-5


def _network(rng, spec):
    # distance sensors high on the walls/ceiling, the rest on tripods (seed 000 §5 set-ups)
    return [random_sensors(rng, n, k, height=(4.0, 6.0) if k == "distance" else (1.0, 2.0)) for k, n in spec]


def _points(rng, n):
    return np.column_stack([rng.uniform(5, 15, n), rng.uniform(5, 15, n), rng.uniform(0.5, 3.0, n)])


@pytest.mark.parametrize("name", list(NETWORKS))
def test_mean_nees_is_three(name):
    """≥ 5000 random epochs per network type; mean NEES within 3 ± 0.15 (SE √(6/5000) = 0.035)."""
    rng = np.random.default_rng(100 + list(NETWORKS).index(name))
    X = _points(rng, 6000)
    sol = solve(observe(rng, _network(rng, NETWORKS[name]), X, SIG_D, SIG_A))
    assert sol.ok.sum() >= 5000
    e = (sol.x - X)[sol.ok]
    nees = np.einsum("bi,bij,bj->b", e, np.linalg.inv(sol.cov[sol.ok]), e)
    print(f"{name}: n={len(nees)} mean NEES={nees.mean():.3f}")
    assert abs(nees.mean() - 3.0) <= 0.15


def _crb(sensors, X, sig_d, sig_a):
    """Cramér–Rao bound from the Jacobian of an independent nonlinear least-squares formulation:
    direct residuals d − ‖X − X0‖, θ − atan2(y, x), φ − asin(z/ρ), whitened by σ (scipy)."""
    def model(x):
        out = []
        for s in sensors:
            for p, R in zip(s["pos"], s["R"]):
                loc = R.T @ (x - p)
                rho = np.linalg.norm(loc)
                if s["kind"] in ("distance", "hybrid"):
                    out.append(rho / (sig_d[0] + sig_d[1] * np.linalg.norm(X - p)))
                if s["kind"] in ("angles", "hybrid"):
                    out.append(np.arctan2(loc[1], loc[0]) / sig_a)
                    out.append(np.arcsin(loc[2] / rho) / sig_a)
        return np.array(out)
    target = model(X)
    J = least_squares(lambda x: model(x) - target, X + 1e-4, method="lm", xtol=1e-15).jac
    return np.linalg.inv(J.T @ J)


@pytest.mark.parametrize("name", list(NETWORKS))
def test_error_covariance_matches_cramer_rao_bound(name):
    """5000 noisy epochs of one point: the empirical error covariance lies within 5 % of the CRB
    (trace), and the engine's stated covariance within 1 %."""
    rng = np.random.default_rng(200 + list(NETWORKS).index(name))
    sensors = _network(rng, NETWORKS[name])
    X0 = np.array([9.0, 11.0, 1.5])
    X = np.tile(X0, (5000, 1))
    sol = solve(observe(rng, sensors, X, SIG_D, SIG_A))
    assert sol.ok.all()
    crb = _crb(sensors, X0, SIG_D, SIG_A)
    emp = np.cov((sol.x - X0).T)
    ratio = np.trace(emp) / np.trace(crb)
    print(f"{name}: tr(empirical)/tr(CRB) = {ratio:.4f}")
    assert abs(ratio - 1) < 0.05
    np.testing.assert_allclose(sol.cov.mean(axis=0), crb, atol=0.01 * np.trace(crb))


def _one_angle_sensor_batch(pos, R, theta, phi, sig=1e-4):
    b = ObsBatch.allocate(1, 0, len(pos), 0)
    b.a_pos[0], b.a_R[0] = pos, R
    b.a_val[0, :, 0], b.a_val[0, :, 1] = theta, phi
    b.a_cov[0] = np.eye(2) * sig**2
    b.a_mask[0] = True
    return b


@pytest.mark.parametrize("az_deg", [90.0, -90.0, 0.0, 180.0, 45.0])
@pytest.mark.parametrize("el_deg", [0.0, 60.0, 89.99, -89.0])
def test_angular_rows_exact_at_every_azimuth_and_elevation(az_deg, el_deg):
    """Seed 000 eq. 20's second row vanishes where cos θ = 0; the engine's rows must not."""
    X = np.array([1.0, 2.0, 3.0])
    dirs = []
    # sensor 1 sees X exactly at (az, el); sensors 2, 3 from other places, identity rotations
    az, el = np.radians(az_deg), np.radians(el_deg)
    u = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    pos = [X - 4.0 * u, np.array([6.0, 0.0, 0.0]), np.array([0.0, -5.0, 1.0])]
    R = [np.eye(3)] * 3
    for p in pos:
        v = X - p
        dirs.append((np.arctan2(v[1], v[0]), np.arcsin(v[2] / np.linalg.norm(v))))
    th, ph = np.array(dirs).T
    sol = solve(_one_angle_sensor_batch(np.array(pos), np.array(R), th, ph))
    assert sol.status[0] == "ok"
    np.testing.assert_allclose(sol.x[0], X, atol=1e-9)
    assert np.all(np.isfinite(sol.cov[0])) and np.all(np.linalg.eigvalsh(sol.cov[0]) > 0)


def _ray_and_sphere(X, cam, lt):
    b = ObsBatch.allocate(1, 1, 1, 0)
    v = X - cam
    b.a_pos[0, 0], b.a_val[0, 0] = cam, (np.arctan2(v[1], v[0]), np.arcsin(v[2] / np.linalg.norm(v)))
    b.a_cov[0, 0], b.a_mask[0, 0] = np.eye(2) * 1e-8, True
    b.d_pos[0, 0], b.d_val[0, 0], b.d_var[0, 0], b.d_mask[0, 0] = lt, np.linalg.norm(X - lt), 1e-8, True
    return solve(b)


def test_one_ray_and_one_distance():
    """One angular sensor + one distance (seed 000 §5.3 interferometer + camera): the ray cut by
    the sphere. One cut in front of the camera: that is the point. Two cuts: said, not guessed."""
    X = np.array([2.0, 1.0, 1.0])
    sol = _ray_and_sphere(X, np.zeros(3), np.array([0.3, 0.2, 0.0]))
    assert sol.status[0] == "ok"
    np.testing.assert_allclose(sol.x[0], X, atol=1e-7)
    assert _ray_and_sphere(X, np.zeros(3), np.array([4.0, 0.0, 0.0])).status[0] == "ambiguous"


def test_degenerate_and_unobservable_verdicts():
    # two angular sensors on one line with the target: the rays coincide, depth is undetermined
    X = np.array([5.0, 0.0, 0.0])
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b = _one_angle_sensor_batch(pos, np.array([np.eye(3)] * 2), np.zeros(2), np.zeros(2))
    assert solve(b).status[0] in ("degenerate", "unobservable")
    # a single angular sensor: 2 equations for 3 unknowns
    b1 = _one_angle_sensor_batch(pos[:1], np.array([np.eye(3)]), np.zeros(1), np.zeros(1))
    assert solve(b1).status[0] == "unobservable"
    del X


def test_rotated_sensors_use_seed000_rotation():
    """A hybrid sensor with R(ω, φ, κ) recovers a point from its local spherical measurement."""
    R = rotation(0.3, -0.2, 1.1)
    p = np.array([1.0, 2.0, 0.5])
    X = np.array([4.0, -1.0, 2.0])
    loc = R.T @ (X - p)
    b = ObsBatch.allocate(1, 0, 0, 1)
    b.h_pos[0, 0], b.h_R[0, 0] = p, R
    b.h_val[0, 0] = (np.linalg.norm(loc), np.arctan2(loc[1], loc[0]), np.arcsin(loc[2] / np.linalg.norm(loc)))
    b.h_cov[0, 0], b.h_mask[0, 0] = np.diag([1e-10, 1e-10, 1e-10]), True
    sol = solve(b)
    np.testing.assert_allclose(sol.x[0], X, atol=1e-9)
    assert sol.dof[0] == 0


def test_many_samples_of_one_angular_sensor_are_a_ray_not_a_point():
    """Issue 31: a photodiode seen by one base station only, 87 samples of it in a calibration's
    start, came back 'ok' at the station's origin. Any number of one sensor's angles fix a ray."""
    n = 40
    rng = np.random.default_rng(3)
    pos = np.zeros((n, 3))
    th, ph = 0.3 + rng.normal(0, 1e-5, n), -0.2 + rng.normal(0, 1e-5, n)
    sol = solve(_one_angle_sensor_batch(pos, np.array([np.eye(3)] * n), th, ph))
    assert sol.status[0] == "unobservable"
    # the same samples from two places are a point again
    pos[n // 2 :] = [0.0, 1.0, 0.0]
    X = np.array([3.0, 1.0, -0.5])
    v = X - pos
    th, ph = np.arctan2(v[:, 1], v[:, 0]), np.arcsin(v[:, 2] / np.linalg.norm(v, axis=1))
    sol = solve(_one_angle_sensor_batch(pos, np.array([np.eye(3)] * n), th, ph))
    assert sol.status[0] == "ok" and np.allclose(sol.x[0], X, atol=1e-6)
