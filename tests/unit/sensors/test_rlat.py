"""Rotary-laser pulse times → (θ, φ): book_ch1-3 B7, B8, and an independent ray-tracing of the
rotating fan beams."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from lvmd.fusion.gls import ObsBatch, solve
from lvmd.sensors.rlat import Transmitter

TX = Transmitter(rev_hz=50.0, tilt=(np.radians(30), np.radians(-30)), gamma=(0.0, np.radians(90)))


def test_B7_timing_to_angles():
    ang, _, valid = TX.angles(0.0, 1.54831e-3, 7.89614e-3)
    assert valid
    assert np.degrees(ang[1]) == pytest.approx(20.000, abs=1e-3)   # elevation (book: θ)
    assert np.degrees(ang[0]) == pytest.approx(40.000, abs=1e-3)   # azimuth (book: φ)
    np.testing.assert_allclose(TX.hit_times(np.radians(40), np.radians(20)), [1.54831e-3, 7.89614e-3], atol=5e-9)


def _ray_traced_hits(tx: Transmitter, s: np.ndarray) -> list[float]:
    """Head angles at which each fan sweeps over direction s, by root-finding on the rotating
    plane itself (no use of the closed form): n_k(ψ)·s = 0 with the emitting half-plane in front."""
    out = []
    for lam, gam in zip(tx.tilt, tx.gamma):
        def n_dot_s(psi):
            a = psi - gam
            e_t = np.array([-np.sin(a), np.cos(a), 0.0])
            return np.sin(lam) * s[2] - np.cos(lam) * (e_t @ s)
        grid = np.linspace(0, 2 * np.pi, 3601)
        vals = [n_dot_s(p) for p in grid]
        roots = []
        for p0, p1, v0, v1 in zip(grid[:-1], grid[1:], vals[:-1], vals[1:]):
            if v0 == 0 or v0 * v1 < 0:
                r = brentq(n_dot_s, p0, p1, xtol=1e-15)
                a = r - gam
                if np.array([np.cos(a), np.sin(a), 0.0]) @ s > 0:   # the back-plane root is rejected
                    roots.append(r)
        assert len(roots) == 1
        out.append(roots[0])
    return out


def test_inversion_against_independent_ray_tracing():
    rng = np.random.default_rng(3)
    tx = Transmitter(rev_hz=49.37, tilt=(np.radians(31.2), np.radians(-29.1)), gamma=(0.05, 1.62))
    for _ in range(40):
        theta = rng.uniform(-np.pi, np.pi)
        phi = rng.uniform(-0.9, 0.9) * tx.max_elevation
        s = np.array([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)])
        psi1, psi2 = _ray_traced_hits(tx, s)
        t_s = 0.123
        ang, cov, valid = tx.angles(t_s, t_s + psi1 / tx.omega, t_s + psi2 / tx.omega, sigma_t=20e-9)
        assert valid
        assert np.angle(np.exp(1j * (ang[0] - theta))) == pytest.approx(0, abs=1e-9)
        assert ang[1] == pytest.approx(phi, abs=1e-9)
        assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_angle_covariance_matches_timing_jitter_monte_carlo():
    rng = np.random.default_rng(4)
    theta, phi, sig = 0.7, 0.3, 30e-9
    t1, t2 = TX.hit_times(theta, phi)
    n = 20000
    ang, cov, _ = TX.angles(rng.normal(0, sig, n), t1 + rng.normal(0, sig, n), t2 + rng.normal(0, sig, n), sigma_t=sig)
    mc, stated = np.cov(ang.T), cov.mean(0)
    np.testing.assert_allclose(np.diag(mc), np.diag(stated), rtol=0.05)
    assert abs(mc[0, 1] - stated[0, 1]) < 0.05 * np.sqrt(stated[0, 0] * stated[1, 1])
    # digest §3.3 sensitivity: σ_φ ≈ ω σ_Δt / (2 tan λ) at φ = 0
    _, c0, _ = TX.angles(0.0, *TX.hit_times(0.0, 0.0), sigma_t=sig)
    assert np.sqrt(c0[1, 1]) == pytest.approx(TX.omega * np.sqrt(2) * sig / (2 * np.tan(np.radians(30))), rel=1e-6)


def test_out_of_reach_pulses_are_invalid():
    """A pulse pair implying an elevation the fans' optics cannot reach is not an observation."""
    tx = Transmitter(rev_hz=50.0, fan_extent=np.radians(45))
    t = tx.hit_times(0.3, np.radians(55))
    _, _, valid = tx.angles(0.0, *t)
    assert not valid
    _, _, valid = tx.angles(0.0, *tx.hit_times(0.3, np.radians(40)))
    assert valid


def test_B8_two_transmitters_triangulate():
    """book_ch1-3 B8: T1 (0,0,0), T2 (10,0,0), identity; (az, el) given → X = (4, 3, 1.5)."""
    b = ObsBatch.allocate(1, 0, 2, 0)
    b.a_pos[0] = [[0, 0, 0], [10, 0, 0]]
    b.a_val[0] = np.radians([[36.8699, 16.6992], [153.4349, 12.6044]])
    b.a_cov[0] = np.eye(2) * 1e-10
    b.a_mask[0] = True
    sol = solve(b)
    np.testing.assert_allclose(sol.x[0], [4.0, 3.0, 1.5], atol=2e-4)
