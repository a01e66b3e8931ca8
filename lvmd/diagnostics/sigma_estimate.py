"""σ̂ from calibration data (book §§6.4.1, 6.5.1, 6.6.1; book_ch6-8 §5(a) "σ̂ estimation tool").

Observations of targets at known reference positions (a laser tracker's points, a calibrated
artefact, or a simulator's truth) give one residual per observed component: measured minus the
value the reference position predicts (distance ‖X − X0‖; angles by DESIGN.md §4). Per sensor
and component the tool reports the count M, the sample mean, the zero-mean RMS
σ̂ = √(Σε²/M) (book eqs. 6.10 / 6.21 / 6.31: divisor M, the reference being error-free), the
sample standard deviation, and a χ² goodness-of-fit test of normality on equiprobable classes
(book §6.4.1 checks normality the same way). The result is written as a versioned artefact with
its provenance, plus the `sigma = {…}` table to paste into the site file.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import IO, Any

import numpy as np

from lvmd.distributions import chi2_sf, norm_ppf
from lvmd.errors import WireError
from lvmd.geometry import cartesian_to_spherical, to_local
from lvmd.model import Observation, bounded_lines, parse_json
from lvmd.site import Site

ARTEFACT = "lvm.sigma/1"


@dataclass
class ComponentStats:
    n: int
    mean: float
    sigma_hat: float  # zero-mean RMS, divisor n
    sd: float  # sample SD about the mean, divisor n − 1
    gof_chi2: float | None
    gof_dof: int | None
    gof_p: float | None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def normality_gof(eps: np.ndarray, classes: int | None = None) -> tuple[float, int, float] | None:
    """χ² goodness of fit of N(mean, sd) on k equiprobable classes (k ≈ 2·M^0.4, ≥ 5 expected per
    class); ν = k − 3 (two parameters estimated). None when M is too small."""
    m = len(eps)
    k = classes or int(min(max(2 * m**0.4, 4), m // 5))
    if k < 4:
        return None
    mu, sd = float(np.mean(eps)), float(np.std(eps, ddof=1))
    if sd <= 0:
        return None
    edges = norm_ppf(np.linspace(0, 1, k + 1)[1:-1], mu, sd)
    observed = np.bincount(np.searchsorted(edges, eps), minlength=k)
    chi2 = float(np.sum((observed - m / k) ** 2 / (m / k)))
    dof = k - 3
    return chi2, dof, float(chi2_sf(chi2, dof))


def component_stats(eps: np.ndarray) -> ComponentStats:
    eps = np.asarray(eps, float)
    g = normality_gof(eps)
    return ComponentStats(
        len(eps),
        float(np.mean(eps)),
        float(np.sqrt(np.mean(eps**2))),
        float(np.std(eps, ddof=1)) if len(eps) > 1 else float("nan"),
        *(g if g else (None, None, None)),
    )


class References:
    """Reference positions per target, looked up by time (nearest within `max_dt_s`)."""

    def __init__(self, max_dt_s: float) -> None:
        self.max_dt_ns = int(max_dt_s * 1e9)
        self._t: dict[str, list[int]] = {}
        self._x: dict[str, list[np.ndarray]] = {}

    def add(self, target: str, t_ns: int, x: np.ndarray) -> None:
        self._t.setdefault(target, []).append(t_ns)
        self._x.setdefault(target, []).append(np.asarray(x, float))

    def finish(self) -> None:
        for tgt in self._t:
            order = np.argsort(self._t[tgt], kind="stable")
            self._t[tgt] = [self._t[tgt][i] for i in order]
            self._x[tgt] = [self._x[tgt][i] for i in order]

    def at(self, target: str | None, t_ns: int) -> np.ndarray | None:
        ts = self._t.get(target or "")
        if not ts:
            return None
        i = bisect.bisect_left(ts, t_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(ts)), key=lambda j: abs(ts[j] - t_ns))
        return self._x[target or ""][best] if abs(ts[best] - t_ns) <= self.max_dt_ns else None


def residuals(site: Site, obs: Observation, X: np.ndarray) -> dict[str, float]:
    """Measured − predicted per component of one observation at reference position X."""
    s = site.sensors[obs.sensor]
    d, th, ph = (float(v) for v in cartesian_to_spherical(to_local(s.R, s.position, X)))
    out = {}
    if "d" in obs.values:
        out["d"] = obs.values["d"] - d
    if "theta" in obs.values:
        out["theta"] = float(np.angle(np.exp(1j * (obs.values["theta"] - th))))  # wrapped to (−π, π]
        out["phi"] = obs.values["phi"] - ph
    return out


def estimate(
    site: Site, obs_lines: IO[str], ref_lines: IO[str], max_dt_s: float = 0.002, errors: IO[str] | None = None
) -> dict[str, Any]:
    """The `lvm.sigma/1` artefact: per sensor and component, the statistics above."""
    refs = References(max_dt_s)
    for lineno, line in bounded_lines(ref_lines):
        if line is not None and not line.strip():
            continue
        try:
            if line is None:
                raise ValueError("line too long")
            p = parse_json(line)
            x = np.asarray(p["x"], float).reshape(3)
            if not isinstance(p["target"], str) or not np.all(np.isfinite(x)):
                raise ValueError("expected {target: str, t_ns: int, x: [3 finite numbers]}")
            refs.add(p["target"], int(p["t_ns"]), x)
        except (ValueError, KeyError, TypeError, OverflowError) as e:
            if errors:
                print(f"reference line {lineno}: {e}", file=errors)
    refs.finish()
    eps: dict[str, dict[str, list[float]]] = {}
    skipped = {"bad": 0, "unknown_sensor": 0, "no_reference": 0, "tilt": 0}
    for lineno, line in bounded_lines(obs_lines):
        if line is not None and not line.strip():
            continue
        try:
            if line is None:
                raise WireError("(root)", "line too long")
            o = Observation.from_json(line)
        except WireError as e:
            skipped["bad"] += 1
            if errors:
                print(f"observation line {lineno}: {e}", file=errors)
            continue
        if o.sensor not in site.sensors:
            skipped["unknown_sensor"] += 1
            continue
        if o.kind == "tilt":
            skipped["tilt"] += 1
            continue
        X = refs.at(o.target, o.t_ns)
        if X is None:
            skipped["no_reference"] += 1
            continue
        for comp, r in residuals(site, o, X).items():
            eps.setdefault(o.sensor, {}).setdefault(comp, []).append(r)
    sensors = {
        sid: {c: component_stats(np.array(v)).to_dict() for c, v in sorted(comps.items())}
        for sid, comps in sorted(eps.items())
    }
    return {
        "schema": ARTEFACT,
        "site": site.name,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "max_dt_s": max_dt_s,
        "skipped": skipped,
        "sensors": sensors,
        "site_sigma": {
            sid: {c: round(st["sigma_hat"], 9) for c, st in comps.items()} for sid, comps in sensors.items()
        },
    }
