"""The tracker's compiled step (lvmd.fusion.kalman) against the numpy forms it replaces: the rows of
`lvmd.fusion.equations.observation_rows` and the EKF step of `lvmd.fusion.tracking` (predict by
`transition`, standard-form update), on random tracks, sensors and observations of every kind."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.fusion import kalman
from lvmd.fusion.equations import observation_rows
from lvmd.fusion.tracking import transition
from lvmd.geometry import rotation

KINDS = ("distance", "angles", "hybrid")
KERN = kalman.kernels()


def _case(rng, kind):
    """A sensor, a point 1–15 m from it, an observation of it with noise, and its covariance."""
    X0 = rng.uniform(-5, 5, 3)
    Rs = rotation(*rng.uniform(-np.pi, np.pi, 3))
    loc = rng.normal(size=3)
    loc *= rng.uniform(1, 15) / np.linalg.norm(loc)
    X = X0 + Rs @ loc
    d, th, ph = np.linalg.norm(loc), np.arctan2(loc[1], loc[0]), np.arcsin(loc[2] / np.linalg.norm(loc))
    z = {"distance": [d], "angles": [th, ph], "hybrid": [d, th, ph]}[kind]
    m = len(z)
    A = rng.normal(size=(m, m)) * np.array([1e-5, 2e-5, 3e-5][:m])
    cov = A @ A.T + np.eye(m) * 1e-12
    z = np.array(z) + rng.multivariate_normal(np.zeros(m), cov)
    return X0, Rs, X + rng.normal(0, 1e-3, 3), z, cov


@pytest.mark.parametrize("kind", KINDS)
def test_the_rows_of_one_observation_are_those_of_the_epoch_solver(kind):
    rng = np.random.default_rng(1)
    for _ in range(300):
        X0, Rs, X, z, cov = _case(rng, kind)
        r, C, S = np.empty(3), np.zeros((3, 3)), np.zeros((3, 3))
        m = KERN.observation_rows_1(kalman.KIND_CODES[kind], z, cov, X0, Rs, X, r, C, S)
        r0, C0, S0 = observation_rows(kind, z, cov, X0, Rs, X)
        assert m == len(z)
        np.testing.assert_allclose(r[:m], r0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(C[:m], C0, rtol=0, atol=1e-13)
        np.testing.assert_allclose(S[:m, :m], S0, rtol=1e-12, atol=1e-30)


def _reference(s, P, dt, lag, q, kind, z, cov, X0, Rs, gate):
    """The numpy EKF step of the tracker before it was compiled (tracking.Tracker._apply)."""
    if lag > 0:
        r, C, R = observation_rows(kind, z, cov, X0, Rs, s[:3] - lag * s[3:])
        H = np.hstack([C, -lag * C])
        R = R + (q * lag**3 / 3) * (C @ C.T)
    else:
        if dt > 0:
            F, Q = transition(dt, q)
            s, P = F @ s, F @ P @ F.T + Q
        r, C, R = observation_rows(kind, z, cov, X0, Rs, s[:3])
        H = np.hstack([C, np.zeros_like(C)])
    S = H @ P @ H.T + R
    d2 = float(r @ np.linalg.solve(S, r))
    if d2 > gate:
        return s, P, d2, False
    K = P @ H.T @ np.linalg.inv(S)
    P = P - K @ S @ K.T
    return s + K @ r, 0.5 * (P + P.T), d2, True


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("lag", [0.0, 0.03])
def test_one_update_equals_the_numpy_ekf(kind, lag):
    rng = np.random.default_rng(2)
    gates = np.array([0.0, 1e9, 1e9, 1e9])
    for k in range(200):
        X0, Rs, X, z, cov = _case(rng, kind)
        s = np.concatenate([X, rng.normal(0, 0.3, 3)])
        A = rng.normal(size=(6, 6)) * np.array([1e-3] * 3 + [1e-1] * 3)
        P = A @ A.T + np.eye(6) * 1e-10
        dt, q = (0.0 if k % 5 == 0 else rng.uniform(1e-4, 0.05)), rng.uniform(1e-4, 4.0)
        s_out, P_out, info = np.empty(6), np.empty((6, 6)), np.empty(2)
        status = KERN.cv_update(s, P, dt, lag, q, kalman.KIND_CODES[kind], z, cov, X0, Rs, gates, s_out, P_out,
                                  info)
        s_ref, P_ref, d2, _ = _reference(s, P, dt, lag, q, kind, z, cov, X0, Rs, 1e9)
        assert status == kalman.UPDATED and info[1] == len(z)
        np.testing.assert_allclose(info[0], d2, rtol=1e-7)
        np.testing.assert_allclose(s_out, s_ref, rtol=0, atol=1e-12)
        scale = np.sqrt(np.outer(np.diag(P_ref), np.diag(P_ref)))
        assert np.abs(P_out - P_ref).max() <= 1e-7 * scale.max(), np.abs(P_out - P_ref).max()
        assert np.allclose(P_out, P_out.T, rtol=0, atol=0)


def test_a_gated_observation_leaves_the_predicted_state_and_says_so():
    rng = np.random.default_rng(3)
    X0, Rs, X, z, cov = _case(rng, "hybrid")
    s, P = np.concatenate([X, [0.1, 0.0, 0.0]]), np.eye(6) * 1e-8
    z = z + np.array([0.01, 0.0, 0.0])                           # 1 cm along the line of sight
    s_out, P_out, info = np.empty(6), np.empty((6, 6)), np.empty(2)
    gates = np.array([0.0, 6.6, 9.2, 11.3])
    status = KERN.cv_update(s, P, 0.01, 0.0, 1.0, 2, z, cov, X0, Rs, gates, s_out, P_out, info)
    F, Q = transition(0.01, 1.0)
    assert status == kalman.GATED and info[0] > 100 and info[1] == 3   # 1 cm against σ ≈ 0.6 mm after Q
    np.testing.assert_allclose(s_out, F @ s, rtol=0, atol=1e-15)
    np.testing.assert_allclose(P_out, F @ P @ F.T + Q, rtol=1e-12, atol=1e-20)


def test_an_innovation_covariance_that_is_not_positive_definite_is_refused_not_used():
    X0, Rs = np.zeros(3), np.eye(3)
    s, P = np.array([1.0, 2.0, 0.5, 0, 0, 0]), -np.eye(6)          # a broken P: S < 0
    s_out, P_out, info = np.empty(6), np.empty((6, 6)), np.empty(2)
    status = KERN.cv_update(s, P, 0.0, 0.0, 1.0, 0, np.array([2.3]), np.eye(1) * 1e-6, X0, Rs,
                              np.array([0.0, 6.6, 9.2, 11.3]), s_out, P_out, info)
    assert status == kalman.SINGULAR and np.isnan(info[0])
    np.testing.assert_array_equal(s_out, s)


def test_the_small_inverse_equals_numpys_to_the_accuracy_the_condition_allows():
    rng = np.random.default_rng(3)
    out = np.zeros((3, 3))
    for m in (1, 2, 3):
        for _ in range(200):
            A = rng.normal(size=(m, m)) * np.logspace(-6, -3, m)  # m² to µrad²·m²: mixed scales
            S = np.zeros((3, 3))
            S[:m, :m] = A @ A.T + np.eye(m) * 1e-14
            ref = np.linalg.inv(S[:m, :m])
            # both are backward stable: forward errors O(m·cond·ε) each (Higham, Accuracy and
            # Stability of Numerical Algorithms, §10.1, §14.1)
            bound = 2 * 10 * m * np.linalg.cond(S[:m, :m]) * np.finfo(float).eps
            assert KERN._inverse_spd(S, m, out)
            assert np.linalg.norm(out[:m, :m] - ref) <= bound * np.linalg.norm(ref), m
    indefinite = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert not KERN._inverse_spd(indefinite, 3, out)


def test_the_tip_of_two_tracks_is_book_eq_8_86_at_the_newer_time_with_its_length_check():
    """tip_of_tracks against the Jacobian product of book eq. 8.86 (`probe.probe_tip`) on the two
    tracks predicted by `tracking.transition`, and against `propagated_sigma_AB` for ε_AB's σ."""
    from lvmd.diagnostics.checks import propagated_sigma_AB
    from lvmd.fusion.probe import joint_cov, probe_tip

    rng = np.random.default_rng(4)
    for k in range(100):
        A = rng.normal(size=3)
        B = A + rng.normal(size=3) * 0.3
        states = []
        for x in (A, B):
            a = rng.normal(size=(6, 6)) * np.array([1e-3] * 3 + [1e-1] * 3)
            states.append((np.concatenate([x, rng.normal(0, 0.5, 3)]), a @ a.T))
        (sA, PA), (sB, PB) = states
        dtA, dtB = (rng.uniform(0, 0.05), 0.0) if k % 2 else (0.0, rng.uniform(0, 0.05))
        q = rng.uniform(0.01, 4.0)
        d_AV, d_AB, s1, s2 = rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.5), rng.uniform(0, 1e-4), rng.uniform(0, 1e-4)
        V, cov_V, length = np.empty(3), np.empty((3, 3)), np.empty(2)
        KERN.tip_of_tracks(sA, PA, dtA, sB, PB, dtB, q, d_AV, d_AB, s1, s2, V, cov_V, length)
        (F, Q), (G, W) = transition(dtA, q), transition(dtB, q)
        a, Pa = F @ sA, F @ PA @ F.T + Q
        b, Pb = G @ sB, G @ PB @ G.T + W
        V0, S0 = probe_tip(a[:3], b[:3], joint_cov(Pa[:3, :3], Pb[:3, :3]), d_AV, d_AB, s1, s2)
        np.testing.assert_allclose(V, V0, rtol=0, atol=1e-13)
        np.testing.assert_allclose(cov_V, S0, rtol=1e-9, atol=1e-18)
        assert length[0] == pytest.approx(np.linalg.norm(b[:3] - a[:3]) - d_AB, abs=1e-13)
        assert length[1] == pytest.approx(propagated_sigma_AB(a[:3], b[:3], Pa[:3, :3], Pb[:3, :3], s2), rel=1e-9)


def test_a_user_with_no_writable_cache_gets_a_private_one_and_never_a_shared_one(tmp_path, monkeypatch):
    """numba's cache holds pickles: the fallback directory is this user's, mode 0700, or none."""
    import os

    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(os, "access", lambda *a, **k: False)         # lvmd/ and ~/.cache read-only
    monkeypatch.setattr(kalman.tempfile, "gettempdir", lambda: str(tmp_path))
    kalman._private_cache_dir()
    d = tmp_path / f"lvmd-numba-{os.getuid()}"
    assert os.environ["NUMBA_CACHE_DIR"] == str(d) and (d.stat().st_mode & 0o777) == 0o700
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    d.chmod(0o777)                                                    # writable by others: not used
    kalman._private_cache_dir()
    assert "NUMBA_CACHE_DIR" not in os.environ
