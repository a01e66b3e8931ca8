"""Ultrasound (Cricket) sensor physics (book ch. 7, §7.2.4): the systematic time-of-flight error,
the one-factor model of Moore et al., where a link works at all (Table 7.3) and where the error
model was calibrated. No fusion here: the on-line correction that uses it is
`lvmd.fusion.ultrasound`; the operating-domain check (D1) uses `feasible`.

Two-factor model of the systematic TOF error from threshold detection and attenuation
(book eq. 7.6, weighted fit of Fig. 7.16, full-precision coefficients):
    TOF-Error(d, θ) = K1 + K2·d + K5·θ² + K6·d·θ   [µs; d in mm, θ in degrees]
valid at T = 21 °C, RH = 27 % for parallel transducer faces (Murata MA40S4R, 65 mV threshold).
"""

from __future__ import annotations

import numpy as np

K_FULL = (84.6410, 0.0206548, 0.0314441, 0.00033568)  # book Fig. 7.16
DOMAIN_D_MM = (500.0, 4000.0)
DOMAIN_THETA_DEG = (0.0, 60.0)


def tof_error_us(d_mm, theta_deg, K=K_FULL):
    """Book eq. 7.6: the systematic excess of the measured TOF, µs."""
    d, th = np.asarray(d_mm, float), np.asarray(theta_deg, float)
    return K[0] + K[1] * d + K[2] * th**2 + K[3] * d * th


def moore_distance_mm(s_m_s, tof_us):
    """Book eq. 7.9 (one-factor model of Moore et al.): d = 49.671 + 0.00096·s·TOF, mm."""
    return 49.671 + 0.00096 * np.asarray(s_m_s, float) * np.asarray(tof_us, float)


def feasible(d_mm, theta_deg):
    """Book Table 7.3: no communication at θ = 60° beyond 1.5 m nor at θ = 45° beyond 3.5 m (read as
    θ ≥ 60° and θ ≥ 45° between the tabulated angles)."""
    d, th = np.asarray(d_mm, float), np.asarray(theta_deg, float)
    return ~(((th >= 60.0) & (d > 1500.0)) | ((th >= 45.0) & (d > 3500.0)))


def in_domain(d_mm, theta_deg):
    """Inside the calibrated region of eq. 7.6 (else the correction is an extrapolation)."""
    d, th = np.asarray(d_mm, float), np.asarray(theta_deg, float)
    return (
        (d >= DOMAIN_D_MM[0])
        & (d <= DOMAIN_D_MM[1])
        & (th >= DOMAIN_THETA_DEG[0])
        & (th <= DOMAIN_THETA_DEG[1])
        & feasible(d, th)
    )
