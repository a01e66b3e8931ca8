"""Book ch. 4: sensing models, square-grid pitch sizing, and the placement objectives and genetic
optimiser of the MScMS-I case study (book §4.3.1, §4.5.3; digest book_ch4-5.md Part 1, §4(a)).

Devices are given by position C (3,) and rotation R (local z = the facing direction); points in
the global frame. Every model returns, for points (…, 3), the coverage probability (binary
models: 0 or 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# --- sensing models (book §4.3.1, Fig. 4.3; §4(a)) ----------------------------------------------


def _local(C: np.ndarray, R: np.ndarray, X: np.ndarray) -> np.ndarray:
    return (np.asarray(X, float) - np.asarray(C, float)) @ np.asarray(R, float)


@dataclass
class BinaryDisk:
    """Covered iff within range R of the device (omnidirectional)."""

    R: float

    def p(self, C, Rot, X) -> np.ndarray:
        return (np.linalg.norm(np.asarray(X, float) - C, axis=-1) <= self.R).astype(float)


@dataclass
class ProbabilisticDisk:
    """Book eq. 4.1: p = 1 for r ≤ R − R′, e^(−α r) for R − R′ < r ≤ R + R′, 0 beyond (as printed:
    the exponent is of r itself, so p jumps at R − R′)."""

    R: float
    R_unc: float
    alpha: float

    def p_of_r(self, r) -> np.ndarray:
        r = np.asarray(r, float)
        return np.where(r <= self.R - self.R_unc, 1.0, np.where(r <= self.R + self.R_unc, np.exp(-self.alpha * r), 0.0))

    def p(self, C, Rot, X) -> np.ndarray:
        return self.p_of_r(np.linalg.norm(np.asarray(X, float) - C, axis=-1))


@dataclass
class RangeCone:
    """The ultrasound model of book §4.5.1.1: covered iff h = z_local > 0, h ≤ h_range and the
    distance from the axis ρ ≤ h·tan λ(h), λ(h) interpolated in a user table (h, λ in degrees)."""

    h_table: tuple[float, ...]
    lambda_deg_table: tuple[float, ...]
    h_range: float

    def lam(self, h) -> np.ndarray:
        return np.radians(np.interp(h, self.h_table, self.lambda_deg_table))

    def p(self, C, Rot, X) -> np.ndarray:
        x = _local(C, Rot, X)
        h, rho = x[..., 2], np.hypot(x[..., 0], x[..., 1])
        return ((h > 0) & (h <= self.h_range) & (rho <= h * np.tan(self.lam(np.clip(h, 0, None))))).astype(float)


@dataclass
class CameraFrustum:
    """A camera's field of view 2α_H × 2α_V about its z axis, between d_min and d_max; the range
    scales with the marker diameter (a marker must image to at least `min_px` pixels wide and be no
    closer than `d_min_per_m` per metre of diameter; book §3.3.4: 16 mm → 0.05–3.5 m)."""

    half_h_deg: float
    half_v_deg: float
    f_px: float
    marker_m: float
    min_px: float = 5.7
    d_min_per_m: float = 3.125

    @property
    def d_max(self) -> float:
        return self.f_px * self.marker_m / self.min_px

    @property
    def d_min(self) -> float:
        return self.d_min_per_m * self.marker_m

    def p(self, C, Rot, X) -> np.ndarray:
        x = _local(C, Rot, X)
        z = x[..., 2]
        d = np.linalg.norm(x, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = (
                (z > 0)
                & (np.abs(np.arctan2(x[..., 0], z)) <= math.radians(self.half_h_deg))
                & (np.abs(np.arctan2(x[..., 1], z)) <= math.radians(self.half_v_deg))
            )
        return (ok & (d >= self.d_min) & (d <= self.d_max)).astype(float)


@dataclass
class RotaryLaser:
    """A rotary-laser transmitter: 360° in azimuth about its z axis, elevation within ±fan_deg,
    range ≤ R (book §2.2: ≈ 30 m)."""

    R: float = 30.0
    fan_deg: float = 30.0

    def p(self, C, Rot, X) -> np.ndarray:
        x = _local(C, Rot, X)
        d = np.linalg.norm(x, axis=-1)
        el = np.arcsin(np.clip(x[..., 2] / np.where(d > 0, d, 1.0), -1, 1))
        return ((d <= self.R) & (np.abs(el) <= math.radians(self.fan_deg))).astype(float)


# --- square-grid pitch (book §4.5.3.1, eqs. 4.2–4.5) -----------------------------------------------


def p_max(h, lam_rad) -> np.ndarray:
    """Eq. 4.4: the largest pitch at which a cell at distance h is inside all four corner discs:
    p = h·tan λ(h)/√2 (the disc radius must reach the cell diagonal √2·p, eq. 4.2)."""
    return np.asarray(h, float) * np.tan(lam_rad) / math.sqrt(2.0)


def p_grid(model: RangeCone, h_min: float, h_max: float, samples: int = 200) -> tuple[float, float]:
    """(the book's eq. 4.5 from the two end planes, the robust minimum over a dense h grid). They
    differ when p_MAX(h) has an interior minimum, where eq. 4.5 is not valid (digest [DERIVED])."""
    book = float(min(p_max(h_min, model.lam(h_min)), p_max(h_max, model.lam(h_max))))
    hs = np.linspace(h_min, h_max, samples)
    return book, float(np.min(p_max(hs, model.lam(hs))))


def square_grid(pitch: float, area: tuple[float, float], height: float) -> np.ndarray:
    """Devices at the nodes of a square grid of `pitch` over the area, extended to cover its edges."""
    nx, ny = (math.ceil(L / pitch) + 1 for L in area)
    X, Y = np.meshgrid(np.arange(nx) * pitch, np.arange(ny) * pitch, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, height)])


def coverage_counts(model, C: np.ndarray, R: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Per point, the number of devices covering it (binary models), by brute force."""
    return sum(model.p(C[i], R[i], X) > 0 for i in range(len(C))).astype(int)


# --- placement objectives (book §4.5.3.2, eqs. 4.6–4.12) ----------------------------------------


def o1(n_active: int, n_max: int) -> float:
    """Eq. 4.6: the share of sensors saved."""
    return 1.0 - n_active / n_max


def o2_point(n_cov_a: int, n_cov_b: int, n_min: int) -> float:
    """Eq. 4.8: 1 when both receivers are covered by ≥ n_min devices, else min(n_A, n_B)/n_min."""
    m = min(n_cov_a, n_cov_b)
    return 1.0 if m >= n_min else m / n_min


def o3_point(pdop_a: float, pdop_b: float, pdop_lim: float) -> float:
    """Eq. 4.11: 1 − max(PDOP_A, PDOP_B)/PDOP_lim when below the limit, else 0."""
    worst = max(pdop_a, pdop_b)
    return 1.0 - worst / pdop_lim if worst < pdop_lim else 0.0


def fitness(o: tuple[float, float, float], K: tuple[float, float, float]) -> float:
    """Eq. 4.12: FF = K1·O1 + K2·O2 + K3·O3 with K_i ≥ 0, ΣK = 1."""
    if any(k < 0 for k in K) or abs(sum(K) - 1.0) > 1e-9:
        raise ValueError(f"weights {K}: expected K_i ≥ 0 summing to 1")
    return float(sum(k * v for k, v in zip(K, o, strict=True)))


def pdop(C: np.ndarray, X: np.ndarray) -> float:
    """Position DOP of a multilateration from devices C at X (book §8.6): √tr((AᵀA)⁻¹), A the unit
    vectors; inf when singular."""
    if len(C) < 3:
        return math.inf
    A = (X - C) / np.linalg.norm(X - C, axis=1)[:, None]
    try:
        return float(math.sqrt(np.trace(np.linalg.inv(A.T @ A))))
    except np.linalg.LinAlgError:
        return math.inf
