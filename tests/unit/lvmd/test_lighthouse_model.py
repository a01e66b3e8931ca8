"""lvmd/sensors/rlat.py, the Lighthouse base stations (issue 31 item 1): the plane model against an
independent ray tracing of rotating tilted planes (1e-9 rad), the inversion with the factory
calibration applied, and the covariance against Monte Carlo (NEES ~ χ²(2))."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from lvmd.sensors.rlat import LH2_LAG, lh1_sweep_angles, lh2_plane_angles, lighthouse2, lighthouse_angles

RNG = np.random.default_rng(31)


def _directions(n: int, az: float = 1.0, el: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    tp = np.stack([RNG.uniform(-az, az, n), RNG.uniform(-el, el, n)], -1)
    th, ph = tp[:, 0], tp[:, 1]
    return tp, np.stack([np.cos(ph) * np.cos(th), np.cos(ph) * np.sin(th), np.sin(ph)], -1)


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rotor_angle_of_hit(d: np.ndarray, tilt: float, lag: float) -> float:
    """Ray tracing: the fan is the half-plane through the rotor axis z spanned by its ray ahead
    e_x and the axis, leaning by `tilt` about e_x (its top leads), fixed on the rotor `lag` behind
    the sync; the rotor angle α at which the plane contains the direction d, its ray ahead."""

    def side(alpha: float) -> float:
        normal = _rz(alpha - lag) @ _rx(-tilt) @ np.array([0.0, 1.0, 0.0])
        return float(normal @ d)

    grid = np.linspace(lag - np.pi / 2, lag + np.pi / 2, 721)
    vals = [side(a) for a in grid]
    for a0, a1, v0, v1 in zip(grid[:-1], grid[1:], vals[:-1], vals[1:], strict=True):
        if v0 * v1 <= 0:
            alpha = brentq(side, a0, a1, xtol=1e-15, rtol=1e-15)
            if (_rz(alpha - lag) @ np.array([1.0, 0, 0])) @ d > 0:
                return alpha
    raise AssertionError("no hit")


def test_lh2_planes_against_ray_tracing():
    _, d = _directions(200)
    model = lh2_plane_angles(d)
    for k, tilt in enumerate((np.pi / 6, -np.pi / 6)):
        traced = np.array([_rotor_angle_of_hit(v, tilt, LH2_LAG[k]) for v in d]) - LH2_LAG[k]
        assert np.max(np.abs(traced - model[:, k])) < 1e-9
    # the same station as the planar-fan Transmitter: its hit times are the rotor angles / ω
    tx = lighthouse2(52.2307)
    tp = np.stack([np.arctan2(d[:, 1], d[:, 0]), np.arcsin(d[:, 2])], -1)
    times = tx.hit_times(tp[:, 0], tp[:, 1])
    assert np.max(np.abs(times * tx.omega - (model + np.array(LH2_LAG)))) < 1e-9


def test_lh1_sweeps_against_ray_tracing():
    _, d = _directions(200)
    model = lh1_sweep_angles(d)
    # X rotor: a vertical plane through z turning about z; Y rotor: a plane through y turning about y
    az = np.arctan2(d[:, 1], d[:, 0])
    el_in_xz = np.arctan2(d[:, 2], d[:, 0])
    assert np.max(np.abs(model[:, 0] - az)) < 1e-12
    assert np.max(np.abs(model[:, 1] - el_in_xz)) < 1e-12


CAL2 = (
    {"phase": 0.0, "tilt": -0.0496, "curve": -0.0671, "gibphase": 2.535, "gibmag": -0.0038, "ogeephase": 0.762,
     "ogeemag": -0.2098},
    {"phase": -0.0022, "tilt": 0.0439, "curve": 0.2954, "gibphase": 2.654, "gibmag": -0.0025, "ogeephase": 1.592,
     "ogeemag": -0.1882},
)  # fmt: skip
CAL1 = (
    {"phase": -0.01176, "tilt": np.tan(-0.0033), "curve": 0.00032, "gibphase": -4.316, "gibmag": 0.00119},
    {"phase": 0.02017, "tilt": np.tan(-0.00137), "curve": -0.0026, "gibphase": 0.7407, "gibmag": -0.00927},
)  # values of the same size as the captures' stations broadcast (tests/unit/drivers/test_lighthouse_decode.py)


@pytest.mark.parametrize(("gen", "cal"), [(2, None), (2, CAL2), (1, None), (1, CAL1)])
def test_inversion_recovers_the_direction(gen, cal):
    tp, d = _directions(2000)
    a = (lh2_plane_angles if gen == 2 else lh1_sweep_angles)(d, cal)
    back, cov, residual = lighthouse_angles(gen, a, 1e-5, cal)
    assert np.max(np.abs(back - tp)) < 1e-9 and np.max(residual) < 1e-12
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    if cal is not None:  # the calibration matters: ignoring it is off by far more than the jitter
        wrong, _, _ = lighthouse_angles(gen, a, 1e-5, None)
        assert np.median(np.abs(wrong - tp)) > 1e-3


@pytest.mark.parametrize("gen", [1, 2])
def test_covariance_is_honest(gen):
    """NEES of 4000 noisy inversions (σ = 20 µrad per plane, fixed seed): mean 2 ± 3·√(4/4000)."""
    tp, d = _directions(4000, az=0.8, el=0.6)
    cal = CAL2 if gen == 2 else CAL1
    a = (lh2_plane_angles if gen == 2 else lh1_sweep_angles)(d, cal)
    sigma = 20e-6
    noisy = a + RNG.normal(0, sigma, a.shape)
    back, cov, _ = lighthouse_angles(gen, noisy, sigma, cal)
    e = back - tp
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov), e)
    assert abs(nees.mean() - 2.0) < 3 * np.sqrt(4 / len(nees))
