"""The on-line diagnostics of one solved target, in the book's order (book_ch6-8 §5(a) A1):

  D0 observability → D1 operating domain → D2 sensor physical (T/R) → D3 energy →
  (D4 distance model, on the probe tip: `lvmd.fusion.engine`) → D5 a-priori vs a-posteriori σ.

Thresholds come from α and the observations' own σ at run time (`[diagnostics]` of the site).
D1 and D5 are warnings by default (`domain`/`sigma_test = "warn"`): they are reported, with
`passed: false` when they fail, but decide the verdict only when set to "reject". D2 runs only
where an epoch holds two independent measurements of one link (the two directions of an
ultrasound link, two faces of a tracker); otherwise it is not reported.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lvmd.diagnostics.checks import chi2_quantile, energy_check, energy_dof, transmitter_receiver_check
from lvmd.model import Check, Observation
from lvmd.sensors import domain
from lvmd.site import DiagnosticsSettings, Site


def observability(job: Sequence[Observation], status: str) -> Check:
    """D0: enough equations and a solvable geometry (≥ 4 distances for a multilateration alone,
    book §3.2.2; the solver's verdict for everything else)."""
    n_d = sum(o.kind == "distance" for o in job)
    only_d = n_d == len(job)
    need = 4 if only_d else 1
    n_eq = sum(len(o.components) for o in job)
    passed = status == "ok" and n_eq >= 3 and (not only_d or n_d >= need)
    detail = "" if passed else f"{len(job)} observations ({n_eq} equations), solver: {status}"
    return Check("observability", float(len(job)), float(need), None, None, passed, [], detail)


def operating_domain(site: Site, job: Sequence[Observation], x: np.ndarray) -> Check | None:
    """D1: each observation inside its sensor's operating domain at the solved position: flagged
    by the device, beyond a sensor's `domain = {d_max, half_angle_deg}`, or, for ultrasound
    sensors, outside the 80°/6 m cone and the feasible region of book Table 7.3. Returns None
    when no observation has a domain to check."""
    bad: list[str] = []
    checked = 0
    worst = 0.0
    for o in job:
        s = site.sensors[o.sensor]
        out = domain.outside(s, o.flags, x)
        if out is None:
            continue
        checked += 1
        if not any(f in domain.DOMAIN_FLAGS for f in o.flags):
            worst = max(worst, domain.off_axis_deg(s, x)[1])
        if out:
            bad.append(o.sensor)
    if not checked:
        return None
    return Check(
        "operating_domain",
        worst,
        None,
        None,
        None,
        not bad,
        sorted(set(bad)),
        "" if not bad else f"{len(bad)} observation(s) outside the operating domain",
    )


def _way(o: Observation) -> tuple:
    """Which way a link was measured: the `raw.direction` a two-way device reports (e.g. "T>R",
    "R>T"), else the device that reported it."""
    raw = o.raw if isinstance(o.raw, dict) else {}
    return (raw.get("direction"), raw.get("device"))


def sensor_physical(job: Sequence[Observation], d: DiagnosticsSettings) -> Check | None:
    """D2 (book §6.6, eqs. 6.28–6.35): a link measured both ways in one epoch (the same sensor and
    target, two directions or two devices) must agree: |d_T − d_R| ≤ z_{1−α/2}·σ_TR, σ_TR² the sum
    of the two variances. A link ranged twice the same way is just redundancy for D3 (and on a
    moving target would differ by the motion). With `per_link_alpha = "sidak"` the epoch's
    false-alarm rate is α. None when no link is measured both ways."""
    by_link: dict[str, list[Observation]] = {}
    for o in job:
        if o.kind in ("distance", "hybrid"):
            by_link.setdefault(o.sensor, []).append(o)
    pairs = []
    for v in by_link.values():
        other = next((b for b in v[1:] if _way(b) != _way(v[0])), None)
        if other is not None:
            pairs.append((v[0], other))
    if not pairs:
        return None
    # every link is tested against its own σ: normalise so one threshold fits all
    eps = [(a.values["d"] - b.values["d"]) / np.sqrt(a.cov[0, 0] + b.cov[0, 0]) for a, b in pairs]
    c = transmitter_receiver_check(
        eps, [0.0] * len(eps), 1.0, d.alpha, [a.sensor for a, _ in pairs], sidak=d.per_link_alpha == "sidak"
    )
    c.detail = f"{len(pairs)} link(s) measured both ways; statistic and threshold in σ of the difference"
    return c


def energy(chi2: float, n_eq: int, d: DiagnosticsSettings, residuals: Sequence[float], ids: Sequence[str]) -> Check:
    """D3 (book §6.5): χ² of the normalised residuals against χ²_{1−α}(ν)."""
    return energy_check(chi2, n_eq, d.alpha, d.dof_mode, 3, residuals, ids)


def sigma_ratio(chi2: float, n_eq: int, d: DiagnosticsSettings) -> Check | None:
    """D5 (book §8.6): the a-posteriori s₀ = √(χ²/ν) against the a-priori 1, two-sided:
    χ²_{α/2}(ν) ≤ χ² ≤ χ²_{1−α/2}(ν). A small s₀ means σ a-priori too pessimistic (the
    covariance published is then too large); a large one, too optimistic or a blunder."""
    nu = energy_dof(n_eq, 3, "redundancy")
    if nu < 1:
        return None
    lo, hi = chi2_quantile(d.alpha / 2, nu), chi2_quantile(1 - d.alpha / 2, nu)
    s0 = float(np.sqrt(chi2 / nu))
    passed = bool(lo <= chi2 <= hi)
    detail = f"s0 within [{np.sqrt(lo / nu):.3f}, {np.sqrt(hi / nu):.3f}]"
    if not passed:
        detail += ": σ a-priori too " + ("pessimistic" if chi2 < lo else "optimistic")
    return Check("sigma", s0, float(np.sqrt(hi / nu)), d.alpha, nu, passed, [], detail)


def advisory(d: DiagnosticsSettings) -> set[str]:
    """Checks that are reported but do not decide the verdict."""
    out = set()
    if d.domain == "warn":
        out.add("operating_domain")
    if d.sigma_test == "warn":
        out.add("sigma")
    return out


def run_chain(
    site: Site, job: Sequence[Observation], status: str, x: np.ndarray | None, chi2: float, residuals: Sequence[float]
) -> list[Check]:
    """D0, D1, D2, D3, D5 for one solved target, in that order (D0 alone when it fails)."""
    d = site.diagnostics
    checks = [observability(job, status)]
    if not checks[0].passed or x is None:
        return checks
    ids = [o.sensor for o in job]
    n_eq = sum(len(o.components) for o in job)
    for c in (
        operating_domain(site, job, x),
        sensor_physical(job, d),
        energy(chi2, n_eq, d, residuals, ids),
        sigma_ratio(chi2, n_eq, d),
    ):
        if c is not None:
            checks.append(c)
    warn = advisory(d)
    for c in checks:
        if c.name in warn and not c.passed:
            c.detail = (c.detail + "; " if c.detail else "") + "warning only"
    return checks


def chain_verdict(site: Site, checks: Sequence[Check]) -> str:
    """Book §6.7: accepted when every deciding check passes."""
    warn = advisory(site.diagnostics)
    return "accepted" if all(c.passed for c in checks if c.name not in warn) else "rejected"


def suspect(job: Sequence[Observation], residuals: Sequence[float]) -> int:
    """The observation with the largest |normalised residual| (book §6.7 operator hint)."""
    return int(np.argmax(np.abs(np.asarray(residuals, float)))) if len(job) else -1
