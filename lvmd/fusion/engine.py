"""Fuse closed epochs into `lvm.point/1` points: the one code path of the live loop and `lvmd fuse`.

Per epoch and target: every distance observation becomes a row (sensor position from the site,
σ from the observation's own `cov`); all (epoch, target) pairs are solved in one batched call
(`multilateration.solve_distances`); probes get their tip V (book eq. 3.6) with Σ_V (book §8.7.3)
and the probe-length check (book §6.4). Rejected epochs are returned too, with the failing checks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lvmd.diagnostics.checks import (energy_check, observability_check, probe_length_check,
                                     propagated_sigma_AB, verdict)
from lvmd.fusion.epochs import Epoch
from lvmd.fusion.multilateration import DistanceBatch, solve_distances
from lvmd.fusion.probe import joint_cov, probe_tip
from lvmd.model import Check, FusedPoint, Observation
from lvmd.site import Site

SUPPORTED_KINDS = ("distance",)


@dataclass
class FuseReport:
    """Points of one epoch plus the observations that could not be used, with reasons."""

    epoch: Epoch
    points: list[FusedPoint]
    problems: list[str] = field(default_factory=list)


def _rows(site: Site, obs_list: list[Observation], problems: list[str]) -> list[tuple]:
    rows = []
    for o in obs_list:
        sensor = site.sensors.get(o.sensor)
        if sensor is None:
            problems.append(f"observation from unknown sensor {o.sensor!r} (not in {site.source})")
            continue
        if o.kind not in SUPPORTED_KINDS:
            problems.append(f"sensor {o.sensor!r}: kind {o.kind!r} is not fused by this engine version")
            continue
        rows.append((o.sensor, sensor.position, o.values["d"], float(np.sqrt(o.cov[0, 0])),
                     sensor.boresight, o.t_ns))
    return rows


def fuse_epochs(site: Site, epochs: list[Epoch], method: str = "cooperative") -> list[FuseReport]:
    """Fuse every epoch in one batched solve; returns one report per epoch in the given order."""
    if method != "cooperative":
        raise ValueError(f"method {method!r} is not available in this version (only 'cooperative')")
    reports = [FuseReport(e, []) for e in epochs]
    jobs: list[tuple[int, str, list[tuple]]] = []  # (report index, target, rows)
    for i, ep in enumerate(epochs):
        for target in ep.targets:
            obs = [o for o in ep.observations if o.target == target]
            jobs.append((i, target, _rows(site, obs, reports[i].problems)))
    if not jobs:
        return reports
    n_max = max(1, max(len(r) for _, _, r in jobs))
    B = len(jobs)
    anchors = np.zeros((B, n_max, 3))
    front = np.zeros((B, n_max, 3))
    d = np.ones((B, n_max))
    sigma = np.ones((B, n_max))
    mask = np.zeros((B, n_max), dtype=bool)
    for b, (_, _, rows) in enumerate(jobs):
        for k, (_, pos, dist, sig, bore, _) in enumerate(rows):
            anchors[b, k], d[b, k], sigma[b, k], front[b, k], mask[b, k] = pos, dist, sig, bore, True
    sol = solve_distances(DistanceBatch(anchors, d, sigma, mask, front))

    alpha, dof_mode = site.diagnostics.alpha, site.diagnostics.dof_mode
    solved: dict[tuple[int, str], FusedPoint] = {}
    for b, (i, target, rows) in enumerate(jobs):
        ids = [r[0] for r in rows]
        n = len(rows)
        checks = [observability_check(n, str(sol.status[b]))]
        ok = checks[0].passed
        if ok:
            norm_res = sol.residuals[b, :n] / sigma[b, :n]
            checks.append(energy_check(float(sol.chi2[b]), n, alpha, dof_mode, 3, norm_res, ids))
        t_ns = int(np.mean([r[5] for r in rows])) if rows else reports[i].epoch.t_first_ns
        p = FusedPoint(
            site=site.name, target=target, t_ns=t_ns,
            x=sol.x[b].copy() if ok else None, cov=sol.cov[b].copy() if ok else None,
            method=method, sensors=sorted(set(ids)), n_obs=n, dof=max(n - 3, 0),
            chi2=float(sol.chi2[b]) if ok else None,
            s0=float(np.sqrt(sol.chi2[b] / (n - 3))) if ok and n > 3 else None,
            iterations=int(sol.iterations[b]), verdict=verdict(checks), checks=checks,
        )
        reports[i].points.append(p)
        solved[(i, target)] = p

    for i, ep in enumerate(epochs):
        probe = site.probe_of(ep.targets[0]) if len(ep.targets) == 2 else None
        if probe is not None:
            reports[i].points.append(_tip_point(site, probe, solved[(i, probe.targets[0])],
                                                solved[(i, probe.targets[1])], method))
    return reports


def _tip_point(site: Site, probe, pa: FusedPoint, pb: FusedPoint, method: str) -> FusedPoint:
    """V by book eq. 3.6 with Σ_V by eq. 8.86, and the probe-length check of book §6.4."""
    inherited = [Check(f"{c.name}:{pt.target}", c.statistic, c.threshold, c.alpha, c.dof, c.passed,
                       c.offending, c.detail) for pt in (pa, pb) for c in pt.checks if not c.passed]
    base = dict(site=site.name, target=probe.tip, t_ns=(pa.t_ns + pb.t_ns) // 2, method=method,
                sensors=sorted(set(pa.sensors) | set(pb.sensors)), n_obs=pa.n_obs + pb.n_obs,
                dof=pa.dof + pb.dof, iterations=max(pa.iterations, pb.iterations))
    if pa.x is None or pb.x is None:
        missing = Check("tip_inputs", None, None, None, None, False,
                        [p.target for p in (pa, pb) if p.x is None], "a probe target was not localised")
        return FusedPoint(x=None, cov=None, chi2=None, s0=None, verdict="rejected",
                          checks=[missing] + inherited, **base)
    V, cov_V = probe_tip(pa.x, pb.x, joint_cov(pa.cov, pb.cov), probe.d_AV, probe.d_AB,
                         probe.sigma_d_AV, probe.sigma_d_AB)
    sigma_AB = probe.sigma_AB or propagated_sigma_AB(pa.x, pb.x, pa.cov, pb.cov, probe.sigma_d_AB)
    length = probe_length_check(pa.x, pb.x, probe.d_AB, sigma_AB, site.diagnostics.alpha, probe.targets)
    checks = [length] + inherited
    chi2 = (pa.chi2 or 0.0) + (pb.chi2 or 0.0)
    s0 = float(np.sqrt(chi2 / base["dof"])) if base["dof"] > 0 else None
    return FusedPoint(x=V, cov=cov_V, chi2=chi2, s0=s0,
                      verdict="accepted" if all(c.passed for c in checks) else "rejected",
                      checks=checks, **base)
