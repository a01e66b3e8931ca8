"""Diagnostic checks with thresholds computed at run time from α and σ (book ch. 6).

- observability (in `lvmd.fusion.engine`): a solvable geometry (book_ch6-8 §5(a) D0);
- energy: χ² of the normalised residuals against χ²_{1−α}(ν) (book §6.5, eq. 6.18); ν is N − 3
  (LS redundancy, default) or the book's N − 1 (`dof_mode = "book"`, erratum E2);
- probe_length: ε_AB = ‖B − A‖ − d_AB within ±z_{1−α/2}·σ_AB (book §6.4, eqs. 6.3–6.8).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from lvmd.distributions import chi2_ppf, norm_ppf
from lvmd.model import Check


@lru_cache(maxsize=4096)
def chi2_quantile(p: float, dof: int) -> float:
    """χ²_p(dof), cached: scipy's ppf costs ≈ 0.1 ms a call and the live loop asks thousands of
    times a second for a handful of (p, dof) pairs."""
    return float(chi2_ppf(p, dof))


@lru_cache(maxsize=1024)
def z_quantile(p: float) -> float:
    """z_p of the standard normal, cached (see chi2_quantile)."""
    return float(norm_ppf(p))


def energy_dof(n_obs: int, n_unknowns: int, dof_mode: str) -> int:
    """ν of the energy test: N − n_unknowns (redundancy) or N − 1 (book eq. 6.18)."""
    return n_obs - 1 if dof_mode == "book" else n_obs - n_unknowns


def energy_check(
    chi2: float,
    n_obs: int,
    alpha: float,
    dof_mode: str = "redundancy",
    n_unknowns: int = 3,
    normalised_residuals: Sequence[float] = (),
    ids: Sequence[str] = (),
) -> Check:
    """D3: χ²* = Σ (r_i/σ_i)² ≤ χ²_{1−α}(ν) (book eqs. 6.16–6.18). On failure the observation with
    the largest |r_i/σ_i| is named as the suspect (book §6.7 operator hint)."""
    dof = energy_dof(n_obs, n_unknowns, dof_mode)
    if dof < 1:
        return Check("energy", float(chi2), None, alpha, dof, True, [], "no redundancy: not testable")
    threshold = chi2_quantile(1.0 - alpha, dof)
    passed = bool(chi2 <= threshold)
    offending: list[str] = []
    if not passed and len(normalised_residuals):
        offending = [ids[int(np.argmax(np.abs(normalised_residuals)))]]
    return Check("energy", float(chi2), threshold, alpha, dof, passed, offending)


def probe_length_check(
    A: np.ndarray, B: np.ndarray, d_AB: float, sigma_AB: float, alpha: float, targets: tuple[str, str] = ("A", "B")
) -> Check:
    """D4: |‖B − A‖ − d_AB| ≤ z_{1−α/2}·σ_AB (book eqs. 6.3–6.8, two-sided)."""
    return probe_length_verdict(float(np.linalg.norm(np.asarray(B) - np.asarray(A)) - d_AB), sigma_AB, alpha, targets)


def probe_length_verdict(eps: float, sigma_AB: float, alpha: float, targets: tuple[str, str] = ("A", "B")) -> Check:
    """D4 of a length error ε_AB = ‖B − A‖ − d_AB already computed (`probe_length_check`)."""
    threshold = z_quantile(1.0 - alpha / 2.0) * sigma_AB
    passed = abs(eps) <= threshold
    return Check("probe_length", eps, threshold, alpha, None, passed, [] if passed else list(targets))


def propagated_sigma_AB(A: np.ndarray, B: np.ndarray, cov_A: np.ndarray, cov_B: np.ndarray, sigma_d_AB: float) -> float:
    """σ of ε_AB by the law of propagation: uᵀ(Σ_A + Σ_B)u + σ²_d(A−B), u = (B − A)/‖B − A‖."""
    u = np.asarray(B) - np.asarray(A)
    u = u / np.linalg.norm(u)
    return float(np.sqrt(u @ (np.asarray(cov_A) + np.asarray(cov_B)) @ u + sigma_d_AB**2))


def sigma_hat_zero_mean(residuals: Sequence[float]) -> float:
    """σ̂ = √(Σ ε_j² / M), the zero-mean RMS of book eqs. 6.10 / 6.21 / 6.31."""
    r = np.asarray(residuals, dtype=float)
    return float(np.sqrt(np.mean(r * r)))


def verdict(checks: Sequence[Check]) -> str:
    """Book §6.7: the epoch is accepted only if every check passes."""
    return "accepted" if all(c.passed for c in checks) else "rejected"


def sidak_alpha(alpha: float, n: int) -> float:
    """α per test so that n independent tests together have a false-alarm rate α (Šidák)."""
    return 1.0 - (1.0 - alpha) ** (1.0 / n)


def transmitter_receiver_check(
    d_T: Sequence[float],
    d_R: Sequence[float],
    sigma_TR: float,
    alpha: float,
    ids: Sequence[str] = (),
    sidak: bool = False,
) -> Check:
    """D2, sensor physical diagnostics (book §6.6, eqs. 6.28–6.35): each link measured both ways;
    ε_TR,i = d_T,i − d_R,i must satisfy |ε_TR,i| ≤ z_{1−α/2}·σ̂_TR. With `sidak` the per-link α is
    chosen so that the whole epoch's false-alarm rate is α (book_ch6-8 §5(a))."""
    eps = np.asarray(d_T, float) - np.asarray(d_R, float)
    a = sidak_alpha(alpha, len(eps)) if sidak else alpha
    threshold = z_quantile(1.0 - a / 2.0) * sigma_TR
    bad = np.nonzero(np.abs(eps) > threshold)[0]
    names = list(ids) if len(ids) == len(eps) else [str(i + 1) for i in range(len(eps))]
    worst = float(eps[np.argmax(np.abs(eps))]) if len(eps) else 0.0
    return Check("sensor_physical", worst, threshold, a, None, len(bad) == 0, [names[i] for i in bad])


def energy_from_residuals(
    residuals: Sequence[float], sigma_hat: float, alpha: float, dof_mode: str = "book", n_unknowns: int = 3
) -> tuple[float, Check]:
    """EF = Σ ε²/N (book eq. 6.15) and the energy test χ²* = N·EF/σ̂² (eqs. 6.16–6.18)."""
    eps = np.asarray(residuals, float)
    ef = float(np.mean(eps * eps))
    return ef, energy_check(len(eps) * ef / sigma_hat**2, len(eps), alpha, dof_mode, n_unknowns)
