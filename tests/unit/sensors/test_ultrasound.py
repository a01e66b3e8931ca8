"""Ultrasound TOF correction (book ch. 7): T-US-1, T-US-2, T-US-3, T-US-5 of book_ch6-8.md §5(d),
and a Monte Carlo in the spirit of T-US-4 (book Table 7.4)."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.fusion.ultrasound import correct_tofs
from lvmd.sensors.ultrasound import feasible, moore_distance_mm, tof_error_us


@pytest.mark.parametrize("d, theta, expected", [(1000, 0, 105.30), (2000, 30, 174.39), (3000, 45, 255.60),
                                                (500, 60, 218.24), (4000, 30, 235.84)])
def test_T_US_1_model(d, theta, expected):
    assert tof_error_us(d, theta) == pytest.approx(expected, abs=0.05)


def test_T_US_2_moore_units():
    assert moore_distance_mm(344.0, 5814.0) == pytest.approx(1969.7, abs=0.1)


def test_T_US_5_domain():
    d = np.arange(500, 4501, 500)
    th = np.array([0, 15, 30, 45, 60])
    grid = feasible(d[:, None], th[None, :])
    assert grid.sum() == 37 and grid.size == 45
    assert not feasible(2000, 60) and feasible(1500, 60) and not feasible(4000, 45) and feasible(3500, 45)


BEACONS_MM = np.array([[1000, 750, 2000], [2000, 750, 2000], [3000, 750, 2000], [1000, 2250, 2000],
                       [2000, 2250, 2000], [3000, 2250, 2000], [1500, 1500, 2000], [2500, 1500, 2000]], float)


def test_T_US_3_iterative_correction_noise_free():
    """book_ch6-8 T-US-3: P = (1800, 1400, 400) mm, s = 344 m/s, TOF = d/s + TOF-Error(d, θ):
    uncorrected error 68.6 mm; the book's procedure stops after three localisations, < 0.1 mm."""
    P = np.array([1800.0, 1400.0, 400.0])
    d = np.linalg.norm(BEACONS_MM - P, axis=1)
    theta = np.degrees(np.arccos((BEACONS_MM[:, 2] - P[2]) / d))
    tof = d / 344.0 * 1000.0 + tof_error_us(d, theta)
    c = correct_tofs(BEACONS_MM / 1000.0, tof, 344.0)
    errs = [np.linalg.norm(p * 1000.0 - P) for p in c.positions]
    assert errs[0] == pytest.approx(68.6, abs=0.2)
    assert errs[1] == pytest.approx(0.72, abs=0.05) and errs[2] == pytest.approx(0.04, abs=0.02)
    assert c.iterations == 3 and c.converged and errs[-1] < 0.1
    assert np.all(c.correction_mm < 0) and not c.extrapolated.any()


def test_T_US_4_like_monte_carlo():
    """Synthetic version of book §7.2.5.2 (8 ceiling nodes, 20 points × 8 links × 5 repetitions):
    TOFs carry the eq. 7.6 error plus noise. The two-factor correction removes the bias
    (|μ| < 1 mm) and gives the smallest dispersion; ordering σ_2f < σ_1f < σ_none (Table 7.4)."""
    rng = np.random.default_rng(74)
    s = 344.0
    e_none, e_1f, e_2f = [], [], []
    for _ in range(20):
        P = np.array([rng.uniform(1300, 2700), rng.uniform(1000, 2000), rng.uniform(0, 600)])
        for _ in range(5):
            d = np.linalg.norm(BEACONS_MM - P, axis=1)
            theta = np.degrees(np.arccos((BEACONS_MM[:, 2] - P[2]) / d))
            # attenuation grows with d and θ: so does the TOF noise (book Fig. 7.13 trend; σ 3–10 µs)
            tof = d / s * 1000.0 + tof_error_us(d, theta) + rng.normal(0, 3.0 + 0.002 * d + 0.08 * theta)
            c = correct_tofs(BEACONS_MM / 1000.0, tof, s)
            e_none += list(s * tof * 1e-3 - d)
            e_1f += list(moore_distance_mm(s, tof) - d)
            e_2f += list(c.d_mm - d)
    (m0, s0), (m1, s1), (m2, s2) = ((np.mean(e), np.std(e)) for e in (e_none, e_1f, e_2f))
    print(f"μ/σ mm: none {m0:.1f}/{s0:.1f}, one-factor {m1:.1f}/{s1:.1f}, two-factor {m2:.1f}/{s2:.1f}")
    assert abs(m2) < 1.0 and s2 < s1 < s0
