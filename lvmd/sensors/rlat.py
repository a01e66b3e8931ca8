"""Rotary-laser (R-LAT / iGPS-like) transmitter: pulse times ↔ (θ, φ) of a receiver.

The book describes the principle only in words (book §2.2); this is the planar-fan model of
book_ch1-3.md §3.3 [D], in lvmd's angle names (DESIGN.md §4: θ azimuth, φ elevation; the book
and the digest call them φ and θ). docs/rlat-model.md states the model and its assumptions.

Transmitter frame: z along the spin axis, x along the head direction when the strobe fires
(head angle ψ = 0). The head turns at ω = 2π·rev_hz. Fan k (k = 1, 2) is the half-plane through
the spin axis' origin that contains the horizontal emission direction e_r(ψ − γ_k), tilted by λ_k
from the spin axis; γ_k is its head-angle lag (the site's `rlat.beta = [γ1, γ2]`).
A receiver in direction s = [cos φ cos θ, cos φ sin θ, sin φ] is hit by fan k when
n_k(ψ)·s = 0 and e_r(ψ − γ_k)·s > 0, n_k(ψ) = sin λ_k e_z − cos λ_k e_t(ψ − γ_k); that is at
    ψ_k = θ + γ_k − asin(tan λ_k tan φ)                         (digest eq. D1)
and t_k = t_strobe + ψ_k/ω. Inversion: ω(t2 − t1) − (γ2 − γ1) = g(φ) with
g(φ) = asin(tan λ1 tan φ) − asin(tan λ2 tan φ), strictly increasing for λ1 > 0 > λ2, solved by
bisection; then θ = ω(t1 − t_s) − γ1 + asin(tan λ1 tan φ). Covariance by the implicit-function
Jacobian of (θ, φ) with respect to (t_s, t1, t2) with independent timing jitter.
Not modelled: conical (non-planar) fans (the book's "cone central angle", not given), ω drift
within a revolution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Transmitter:
    rev_hz: float
    tilt: tuple[float, float] = (np.radians(30.0), np.radians(-30.0))  # λ1, λ2
    gamma: tuple[float, float] = (0.0, np.pi / 2)  # γ1, γ2
    fan_extent: float | None = None  # |φ| the fans' optics reach (rad); None: only the geometric limit

    @classmethod
    def from_params(cls, p: dict) -> Transmitter:
        """From a site file's `rlat = {rev_hz, tilt, beta, cone}` table (DESIGN.md §7)."""
        if any(abs(c) > 0 for c in p.get("cone", (0.0, 0.0))):
            raise ValueError("rlat.cone: conical fans are not modelled; only planar fans (cone = [0, 0])")
        return cls(
            float(p["rev_hz"]),
            tuple(p.get("tilt", (np.radians(30), np.radians(-30)))),
            tuple(p.get("beta", (0.0, np.pi / 2))),
            p.get("fan_extent"),
        )

    @property
    def omega(self) -> float:
        return 2 * np.pi * self.rev_hz

    def _g(self, phi):
        l1, l2 = self.tilt
        return np.arcsin(np.tan(l1) * np.tan(phi)) - np.arcsin(np.tan(l2) * np.tan(phi))

    def _solve_g(self, target):
        """φ with g(φ) = target. g is strictly increasing in u = tan φ, so Newton's method in u is
        kept inside a shrinking bracket (a bisection step whenever Newton would leave it); it
        converges in ≈ 5 steps where plain bisection took 64 (the driver runs it for every
        revolution of every transmitter at every photodiode)."""
        a1, a2 = np.tan(self.tilt[0]), np.tan(self.tilt[1])
        umax = np.tan(self.max_elevation) * (1 - 1e-12)
        lo, hi = np.full_like(target, -umax), np.full_like(target, umax)
        u = np.clip(target / (a1 - a2), -umax, umax)  # g ≈ (a1 − a2)·u near 0
        for _ in range(60):
            s1, s2 = np.sqrt(np.maximum(1 - (a1 * u) ** 2, 1e-300)), np.sqrt(np.maximum(1 - (a2 * u) ** 2, 1e-300))
            f = np.arcsin(a1 * u) - np.arcsin(a2 * u) - target
            lo, hi = np.where(f < 0, u, lo), np.where(f < 0, hi, u)
            step = f / (a1 / s1 - a2 / s2)
            new = u - step
            out = (new < lo) | (new > hi)
            new = np.where(out, 0.5 * (lo + hi), new)
            if np.all((np.abs(new - u) < 1e-14) | (np.abs(f) < 1e-15)):
                u = new
                break
            u = new
        return np.arctan(u)

    def _dg(self, phi):
        sec2 = 1.0 / np.cos(phi) ** 2
        out = 0.0
        for lam, sign in zip(self.tilt, (1.0, -1.0), strict=True):
            a = np.tan(lam) * np.tan(phi)
            out = out + sign * np.tan(lam) * sec2 / np.sqrt(np.maximum(1 - a * a, 1e-300))
        return out

    @property
    def max_elevation(self) -> float:
        """|φ| where a fan stops reaching the receiver: |tan λ_k tan φ| = 1."""
        return float(np.pi / 2 - max(abs(self.tilt[0]), abs(self.tilt[1])))

    def hit_times(self, theta, phi) -> np.ndarray:
        """Times of fan 1 and fan 2 after the strobe, in [0, T_rev) (eqs. D1–D2)."""
        theta, phi = np.asarray(theta, float), np.asarray(phi, float)
        psi = np.stack(
            [theta + g - np.arcsin(np.tan(lam) * np.tan(phi)) for lam, g in zip(self.tilt, self.gamma, strict=True)], -1
        )
        return np.mod(psi, 2 * np.pi) / self.omega

    def angles(self, t_strobe, t1, t2, sigma_t: float = 0.0, sigma_strobe: float | None = None):
        """(θ, φ) (…, 2), their covariance (…, 2, 2), and a validity mask, from pulse times in s."""
        if np.ndim(t_strobe) == np.ndim(t1) == np.ndim(t2) == 0:
            return self._angles_scalar(float(t_strobe), float(t1), float(t2), sigma_t, sigma_strobe)
        t_strobe, t1, t2 = (np.asarray(a, float) for a in (t_strobe, t1, t2))
        w = self.omega
        g1, g2 = self.gamma
        dpsi = np.mod(w * (t2 - t1) - (g2 - g1) + np.pi, 2 * np.pi) - np.pi
        gmax = self._g(self.max_elevation * (1 - 1e-12))
        valid = np.abs(dpsi) < gmax
        phi = self._solve_g(np.clip(dpsi, -gmax, gmax))
        if self.fan_extent is not None:
            valid &= np.abs(phi) <= self.fan_extent
        h1 = np.arcsin(np.tan(self.tilt[0]) * np.tan(phi))
        theta = np.mod(w * (t1 - t_strobe) - g1 + h1 + np.pi, 2 * np.pi) - np.pi
        # Jacobian with respect to (t_s, t1, t2)
        dg = self._dg(phi)
        a1 = np.tan(self.tilt[0]) * np.tan(phi)
        dh1 = np.tan(self.tilt[0]) / np.cos(phi) ** 2 / np.sqrt(np.maximum(1 - a1 * a1, 1e-300))
        J = np.zeros((*np.shape(phi), 2, 3))
        J[..., 1, 1], J[..., 1, 2] = -w / dg, w / dg
        J[..., 0, 0] = -w
        J[..., 0, 1] = w - dh1 * w / dg
        J[..., 0, 2] = dh1 * w / dg
        s_s = sigma_t if sigma_strobe is None else sigma_strobe
        S = np.diag([s_s**2, sigma_t**2, sigma_t**2])
        cov = J @ S @ np.swapaxes(J, -1, -2)
        return np.stack([theta, phi], -1), cov, valid

    def _angles_scalar(self, ts: float, t1: float, t2: float, sigma_t: float, sigma_strobe: float | None):
        """`angles` of one revolution in plain floats: the same equations without numpy's
        per-call cost on 0-d arrays (the driver inverts every revolution of every transmitter at
        every photodiode: ≈ 210 → ≈ 20 µs; tests check it equals the array path to 1e-12)."""
        w, two_pi = self.omega, 2 * math.pi
        g1, g2 = self.gamma
        l1, l2 = self.tilt
        a1, a2 = math.tan(l1), math.tan(l2)
        dpsi = (w * (t2 - t1) - (g2 - g1) + math.pi) % two_pi - math.pi
        u_max = math.tan(self.max_elevation * (1 - 1e-12))
        gmax = math.asin(a1 * u_max) - math.asin(a2 * u_max)
        valid = abs(dpsi) < gmax
        phi = self._solve_g_scalar(min(max(dpsi, -gmax), gmax), a1, a2)
        if self.fan_extent is not None:
            valid = valid and abs(phi) <= self.fan_extent
        tp = math.tan(phi)
        h1 = math.asin(a1 * tp)
        theta = (w * (t1 - ts) - g1 + h1 + math.pi) % two_pi - math.pi
        sec2 = 1.0 / math.cos(phi) ** 2
        root1 = math.sqrt(max(1 - (a1 * tp) ** 2, 1e-300))
        dg = a1 * sec2 / root1 - a2 * sec2 / math.sqrt(max(1 - (a2 * tp) ** 2, 1e-300))
        dh1 = a1 * sec2 / root1
        J = ((-w, w - dh1 * w / dg, dh1 * w / dg), (0.0, -w / dg, w / dg))  # ∂(θ, φ)/∂(t_s, t1, t2)
        s_s = sigma_t if sigma_strobe is None else sigma_strobe
        S = (s_s**2, sigma_t**2, sigma_t**2)
        cov = [[sum(J[i][k] * J[j][k] * S[k] for k in range(3)) for j in range(2)] for i in range(2)]
        return np.array([theta, phi]), np.array(cov), np.bool_(valid)

    def _solve_g_scalar(self, target: float, a1: float, a2: float) -> float:
        """`_solve_g` of one value (the same bracketed Newton's method in u = tan φ)."""
        u_max = math.tan(self.max_elevation) * (1 - 1e-12)
        lo, hi = -u_max, u_max
        u = min(max(target / (a1 - a2), -u_max), u_max)
        for _ in range(60):
            s1 = math.sqrt(max(1 - (a1 * u) ** 2, 1e-300))
            s2 = math.sqrt(max(1 - (a2 * u) ** 2, 1e-300))
            f = math.asin(a1 * u) - math.asin(a2 * u) - target
            if f < 0:
                lo = u
            else:
                hi = u
            new = u - f / (a1 / s1 - a2 / s2)
            if new < lo or new > hi:
                new = 0.5 * (lo + hi)
            if abs(new - u) < 1e-14 or abs(f) < 1e-15:
                return math.atan(new)
            u = new
        return math.atan(u)


# --- SteamVR Lighthouse base stations (issue 31 item 1) -------------------------------------------
# The station's frame here is DESIGN.md §4's sensor frame: x straight ahead (libsurvive's −z: its
# stations look along −z), y to the left (its −x), z up (its y; Lighthouse 2's rotor axis).
# Lighthouse 2 is `Transmitter` with two fans tilted ±30° (plus the OOTX tilt) and lags 2π/3, 4π/3
# after the sync, so libsurvive's plane angle is ψ_k − γ_k = θ − asin(tan λ_k tan φ). Lighthouse 1
# has two rotors: the X rotor's vertical fan gives the azimuth θ, the Y rotor's horizontal one
# atan(tan φ / cos θ). The factory calibration (OOTX) enters as libsurvive's reprojection does
# (src/generated/lighthouse_gen1.py, lighthouse_gen2.py at 4fb6d88), written here from its
# equations; with every term zero both are the ideal models above.
LH2_TILT = np.pi / 6
LH2_LAG = (2 * np.pi / 3, 4 * np.pi / 3)
#: libsurvive's fitted curve for the LH2 "curve" term (`calc_cal_series`), highest power first
_LH2_SERIES = (-8.0108022e-06, 0.0028679863, 5.3685255000000001e-06, 0.0076069798, 0.0, 0.0)
CAL_TERMS = ("phase", "tilt", "curve", "gibphase", "gibmag", "ogeephase", "ogeemag")


def lighthouse2(rev_hz: float, tilt_cal: tuple[float, float] = (0.0, 0.0)) -> Transmitter:
    """A Lighthouse 2 station as the planar-fan model: its two fans at ±30° plus the OOTX tilt,
    lags 2π/3 and 4π/3 from the sync (plane 0, plane 1)."""
    return Transmitter(rev_hz, (LH2_TILT + tilt_cal[0], -LH2_TILT + tilt_cal[1]), LH2_LAG)


def _libsurvive_xyz(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, Y, Z) of libsurvive's reprojection (Z = −z of its station frame: ahead) from a
    direction in the station frame here (module note)."""
    return -d[..., 1], d[..., 2], d[..., 0]


def _series(s):
    m, a = _LH2_SERIES[0], 0.0
    for f in _LH2_SERIES:
        a = a * s + m
        m = m * s + f
    return m, a


def lh2_plane_angles(d, cal: tuple[dict, dict] | None = None) -> np.ndarray:
    """Plane angles (…, 2) of directions d (…, 3), station frame, as libsurvive's convention
    measures them (lighthouse_timing), the OOTX calibration of each plane applied. Both planes at
    once: the calibration terms are (2,) arrays on the last axis."""
    X, Y, Z = (v[..., None] for v in _libsurvive_xyz(np.asarray(d, float)))
    c = {k: np.array([(cal[p].get(k, 0.0) if cal else 0.0) for p in (0, 1)]) for k in CAL_TERMS}
    B, rho, r = np.arctan2(Z, X), np.hypot(X, Z), np.sqrt(X * X + Y * Y + Z * Z)
    lam = c["tilt"] + np.array([LH2_TILT, -LH2_TILT])
    asin_arg = np.tan(lam) * Y / rho
    curved = np.sin(B - np.arcsin(asin_arg) + c["ogeephase"]) * c["ogeemag"] + c["curve"]
    mod, acc = _series(np.arcsin(Y / r / np.cos(lam)))
    asin2 = np.arcsin(asin_arg + mod * curved / (np.cos(lam) - acc * curved * np.sin(lam)))
    return B - asin2 + np.sin(B - asin2 + c["gibphase"]) * c["gibmag"] - c["phase"] - np.pi / 2


def lh1_sweep_angles(d, cal: tuple[dict, dict] | None = None) -> np.ndarray:
    """X and Y sweep angles (…, 2) of directions d (…, 3) in libsurvive's Lighthouse 1 convention
    (π·(Δt/400000 − 1/2)), the OOTX calibration applied (its `tilt` as libsurvive keeps it: the
    tangent of the broadcast value)."""
    X, Y, Z = _libsurvive_xyz(np.asarray(d, float))
    out = []
    for axis, (u, v) in enumerate(((X, Y), (-Y, X))):
        c = dict.fromkeys(CAL_TERMS, 0.0) | (dict(cal[axis]) if cal else {})
        ang = np.pi / 2 - np.arctan2(u, Z) - c["phase"]
        ang = ang - np.arcsin(c["tilt"] * v / np.hypot(u, Z))
        ang = ang - np.cos(c["gibphase"] + ang) * c["gibmag"] + c["curve"] * np.arctan2(v, Z) ** 2
        out.append(ang - np.pi / 2)
    return np.stack(out, -1)


def _direction(tp: np.ndarray) -> np.ndarray:
    th, ph = tp[..., 0], tp[..., 1]
    return np.stack([np.cos(ph) * np.cos(th), np.cos(ph) * np.sin(th), np.sin(ph)], -1)


def _ideal_inverse(gen: int, a: np.ndarray, rev_hz: float) -> np.ndarray:
    if gen == 1:
        th = a[..., 0]
        return np.stack([th, np.arctan(np.tan(a[..., 1]) * np.cos(th))], -1)
    tx = lighthouse2(rev_hz)
    t1, t2 = (a[..., 0] + LH2_LAG[0]) / tx.omega, (a[..., 1] + LH2_LAG[1]) / tx.omega
    return tx.angles(np.zeros_like(t1), t1, t2)[0]


def lighthouse_angles(gen: int, a, sigma_a: float, cal: tuple[dict, dict] | None = None, rev_hz: float = 50.0,
                      iterations: int = 8):  # fmt: skip
    """(θ, φ) (…, 2) of the photodiode from its two plane/sweep angles a (…, 2) in libsurvive's
    convention, the OOTX calibration applied, and their covariance (…, 2, 2) from each plane
    angle's standard deviation `sigma_a` (rad: the timing jitter times the rotor's rate), and the
    residual of the inversion. Newton's method on the forward model (`lh2_plane_angles`,
    `lh1_sweep_angles`) from the ideal model's closed form; the Jacobian by central differences."""
    a = np.asarray(a, float)
    fwd = lh2_plane_angles if gen == 2 else lh1_sweep_angles
    tp = _ideal_inverse(gen, a, rev_hz)
    h = 1e-7
    for _ in range(iterations):
        f, J = _forward_and_jacobian(fwd, tp, cal, h)
        r = f - a
        tp = tp - np.linalg.solve(J, r[..., None])[..., 0]
        if np.all(np.abs(r) < 1e-13):
            break
    f, J = _forward_and_jacobian(fwd, tp, cal, h)
    Ji = np.linalg.inv(J)
    cov = sigma_a**2 * Ji @ np.swapaxes(Ji, -1, -2)
    residual = np.abs(f - a).max(axis=-1)
    return tp, cov, residual


#: the five evaluation points of the forward model per Newton step: tp, then ±h on θ and on φ
_STEPS = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def _forward_and_jacobian(fwd, tp: np.ndarray, cal, h: float) -> tuple[np.ndarray, np.ndarray]:
    """The forward model at tp and its Jacobian by central differences, in one call of the model
    on the five points stacked (the model's cost is mostly per call: ≈ 5× fewer numpy calls)."""
    steps = (h * _STEPS).reshape((5,) + (1,) * (tp.ndim - 1) + (2,))
    f = fwd(_direction(tp[None] + steps), cal)
    J = np.stack([(f[1] - f[2]) / (2 * h), (f[3] - f[4]) / (2 * h)], -1)
    return f[0], J
