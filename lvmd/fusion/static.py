"""Static mode (DESIGN.md §11; book §3.3.4 and §2.4: the target is held still and measured over a
period, 1 s for MScMS-II, 2 s for iGPS): the accepted epoch points of a target over
`[fusion] static_period_s` are averaged and tested for stillness.

- Average: the GLS mean of independent epoch positions, x̄ = (Σ Σᵢ⁻¹)⁻¹ Σ Σᵢ⁻¹ xᵢ with covariance
  (Σ Σᵢ⁻¹)⁻¹ (seed 000 eq. 10, the competitive combination, applied over time).
- Stillness: χ² = Σ (xᵢ − x̄)ᵀ Σᵢ⁻¹ (xᵢ − x̄) against χ²_{1−α}(3(n − 1)); a target that moved during
  the period is published with verdict "rejected" (the mean of a moving target is no measurement).
- Rejected epochs are not averaged; they are counted in the `static_average` check.
The covariance assumes the epochs' errors independent; errors common to the whole period
(sensor pose, temperature) are not averaged down, so the stated σ is a floor there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lvmd.diagnostics.checks import chi2_quantile
from lvmd.model import Check, FusedPoint, mean_ns
from lvmd.site import Site


@dataclass
class _Period:
    t_start: int
    points: list[FusedPoint] = field(default_factory=list)
    rejected: int = 0


class StaticAverager:
    """Per target: collects epoch points for one period; `add`/`flush` return finished averages."""

    def __init__(self, site: Site) -> None:
        self.site = site
        self.period_ns = int(site.fusion.static_period_s * 1e9)
        self._open: dict[str, _Period] = {}

    def add(self, p: FusedPoint) -> list[FusedPoint]:
        out = []
        per = self._open.get(p.target)
        if per is not None and p.t_ns - per.t_start >= self.period_ns:
            out.append(self._close(p.target))
            per = None
        if per is None:
            per = self._open[p.target] = _Period(p.t_ns)
        if p.verdict in ("accepted", "degraded") and p.x is not None and p.cov is not None:
            per.points.append(p)
        else:
            per.rejected += 1
        return [o for o in out if o is not None]

    def flush(self, now_ns: int | None = None) -> list[FusedPoint]:
        """Close the periods that ended before `now_ns` (all when None)."""
        done = [t for t, per in self._open.items() if now_ns is None or now_ns - per.t_start >= self.period_ns]
        return [o for o in (self._close(t) for t in done) if o is not None]

    def _close(self, target: str) -> FusedPoint | None:
        per = self._open.pop(target)
        alpha = self.site.diagnostics.alpha
        n = len(per.points)
        summary = Check(
            "static_average",
            float(n),
            None,
            None,
            None,
            n >= 1,
            [],
            f"{n} epoch(s) averaged over {self.site.fusion.static_period_s:g} s, {per.rejected} rejected",
        )
        if n == 0:
            return FusedPoint(
                site=self.site.name,
                target=target,
                t_ns=per.t_start,
                x=None,
                cov=None,
                method="cooperative",
                sensors=[],
                n_obs=0,
                dof=0,
                chi2=None,
                s0=None,
                iterations=0,
                verdict="rejected",
                checks=[summary],
            )
        X = np.array([p.x for p in per.points])
        W = np.linalg.inv(np.array([p.cov for p in per.points]))
        cov = np.linalg.inv(W.sum(0))
        xbar = cov @ np.einsum("nij,nj->i", W, X)
        r = X - xbar
        chi2 = float(np.einsum("ni,nij,nj->", r, W, r))
        dof = 3 * (n - 1)
        checks = [summary]
        if dof:
            thr = chi2_quantile(1.0 - alpha, dof)
            spread = float(np.max(np.linalg.norm(r, axis=1)))
            checks.append(
                Check(
                    "stillness",
                    chi2,
                    thr,
                    alpha,
                    dof,
                    chi2 <= thr,
                    [],
                    f"largest departure from the mean {spread * 1e3:.2f} mm",
                )
            )
        return FusedPoint(
            site=self.site.name,
            target=target,
            t_ns=mean_ns(p.t_ns for p in per.points),
            x=xbar,
            cov=0.5 * (cov + cov.T),
            method=per.points[0].method,
            sensors=sorted({s for p in per.points for s in p.sensors}),
            n_obs=sum(p.n_obs for p in per.points),
            dof=dof,
            chi2=chi2 if dof else None,
            s0=float(np.sqrt(chi2 / dof)) if dof else None,
            iterations=0,
            verdict="accepted" if all(c.passed for c in checks) else "rejected",
            checks=checks,
        )
