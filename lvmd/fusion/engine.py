"""Fuse closed epochs into `lvm.point/1` points: the one code path of the live loop and `lvmd fuse`.

Per epoch and target: every distance, angular and hybrid observation becomes a block of rows
(sensor pose from the site, covariance from the observation's own `cov`); all (epoch, target)
pairs are solved in one batched call of the cooperative GLS (`gls.solve`). Competitive fusion
(seed 000 eqs. 9–11) solves every (epoch, target, system) alone in one batched call, then
combines the positions. Probes get their tip V (book eq. 3.6) with Σ_V (book §8.7.3)
and the probe-length check (book §6.4). Rejected epochs are returned too, with the failing checks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lvmd.diagnostics.chain import advisory, chain_verdict, observability, run_chain, suspect
from lvmd.diagnostics.checks import energy_check, probe_length_check, propagated_sigma_AB
from lvmd.fusion import gls
from lvmd.fusion.admission import refusal
from lvmd.fusion.batch import build_batch
from lvmd.fusion.bodies import BodyPose, solve_bodies
from lvmd.fusion.correspondence import View, match_blobs
from lvmd.fusion.epochs import UNLABELLED, Epoch
from lvmd.fusion.pose_uncertainty import inflated
from lvmd.fusion.probe import joint_cov, probe_tip
from lvmd.model import Check, FusedPoint, Observation, mean_ns
from lvmd.site import Site

METHODS = ("cooperative", "competitive")


@dataclass
class FuseReport:
    """Points of one epoch plus the observations that could not be used, with reasons."""

    epoch: Epoch
    points: list[FusedPoint]
    problems: list[str] = field(default_factory=list)
    #: a rigid body's epoch: its pose (lvm.pose/1, lvmd.fusion.bodies)
    poses: list[BodyPose] = field(default_factory=list)


def _usable(site: Site, obs_list: list[Observation], problems: list[str]) -> list[Observation]:
    """The observations admission accepts (lvmd.fusion.admission; their covariance was checked on
    the way in); the others are named in `problems`."""
    out = []
    for o in obs_list:
        r = refusal(site, o, check_cov=False)
        if r is None:
            out.append(o)
        else:
            problems.append(r.error)
    return out


def _row_residuals(sol: gls.Solution, i: int, job: list[Observation]) -> list[float]:
    """|normalised residual| of each observation of job i, in job order."""
    kd = ka = kh = 0
    out = []
    for o in job:
        if o.kind == "distance":
            out.append(abs(float(sol.d_res[i, kd])))
            kd += 1
        elif o.kind == "angles":
            out.append(float(sol.a_res[i, ka]))
            ka += 1
        else:
            out.append(float(sol.h_res[i, kh]))
            kh += 1
    return out


def fuse_epochs(site: Site, epochs: list[Epoch], method: str = "cooperative") -> list[FuseReport]:
    """Fuse every epoch in one batched solve; returns one report per epoch in the given order."""
    if method not in METHODS:
        raise ValueError(f"method {method!r}: expected one of {METHODS}")
    reports = [FuseReport(e, []) for e in epochs]
    targets: list[tuple[int, str, list[Observation], int]] = []
    body_epochs = [i for i, ep in enumerate(epochs) if ep.group in site.bodies]
    for i, (pose, pts) in zip(body_epochs, solve_bodies(site, [epochs[i] for i in body_epochs]), strict=True):
        reports[i].points += pts
        reports[i].poses.append(pose)
    for i, ep in enumerate(epochs):
        if ep.group in site.bodies:
            continue
        if ep.group == UNLABELLED:
            reports[i].points += _unlabelled(site, ep, reports[i].problems)
            continue
        for target in ep.targets:
            obs = _usable(site, [o for o in ep.observations if o.target == target], reports[i].problems)
            targets.append((i, target, obs, ep.t_first_ns))
    points = (_cooperative if method == "cooperative" else _competitive)(site, targets)
    solved: dict[tuple[int, str], FusedPoint] = {}
    for (i, target, _, _), p in zip(targets, points, strict=True):
        reports[i].points.append(p)
        solved[(i, target)] = p
    for i, ep in enumerate(epochs):
        probe = site.probe_of(ep.targets[0]) if len(ep.targets) == 2 and ep.group not in site.bodies else None
        if probe is not None:
            reports[i].points.append(
                _tip_point(site, probe, solved[(i, probe.targets[0])], solved[(i, probe.targets[1])], method)
            )
    return reports


def _cooperative(site: Site, targets) -> list[FusedPoint]:
    jobs = [obs for _, _, obs, _ in targets]
    if not jobs:
        return []
    sol = _solve_with_poses(site, jobs)
    out = [_point(site, target, job, t0, sol, b) for b, (_, target, job, t0) in enumerate(targets)]
    if site.diagnostics.exclude_and_resolve:
        _exclude_and_resolve(site, targets, sol, out)
    return out


def _solve_with_poses(site: Site, jobs: list[list[Observation]]) -> gls.Solution:
    """The batched GLS of `jobs`; on a calibrated site (sensors with `pose_cov`) solved again from
    that solution with the pose uncertainty in every observation's covariance (pose_uncertainty)."""
    b = build_batch(site, jobs)
    sol = gls.solve(b)
    if not site.has_pose_cov:
        return sol
    x = np.where(np.isfinite(sol.x), sol.x, 0.0)
    again = gls.solve(inflated(site, jobs, b, x), x0=x)
    keep = ~sol.ok  # an epoch the first solve could not localise keeps that verdict
    if keep.any():
        for name in ("x", "cov", "chi2", "dof", "iterations", "status", "d_res", "a_res", "h_res"):
            getattr(again, name)[keep] = getattr(sol, name)[keep]
    return again


def _point(site: Site, target: str, job: list[Observation], t0: int, sol: gls.Solution, b: int) -> FusedPoint:
    """One solved target with its diagnostics chain (book_ch6-8 §5(a): D0, D1, D2, D3, D5)."""
    ids = [o.sensor for o in job]
    n_eq = sum(len(o.components) for o in job)
    ok = str(sol.status[b]) == "ok"
    checks = run_chain(
        site, job, str(sol.status[b]), sol.x[b] if ok else None, float(sol.chi2[b]), _row_residuals(sol, b, job)
    )
    ok = checks[0].passed
    return FusedPoint(
        site=site.name,
        target=target,
        t_ns=_mean_t(job, t0),
        x=sol.x[b].copy() if ok else None,
        cov=sol.cov[b].copy() if ok else None,
        method="cooperative",
        sensors=sorted(set(ids)),
        n_obs=len(job),
        dof=max(n_eq - 3, 0),
        chi2=float(sol.chi2[b]) if ok else None,
        s0=float(np.sqrt(sol.chi2[b] / (n_eq - 3))) if ok and n_eq > 3 else None,
        iterations=int(sol.iterations[b]),
        verdict=chain_verdict(site, checks),
        checks=checks,
    )


#: Checks whose failure one bad observation can explain (and its exclusion cure).
EXCLUDABLE = ("energy", "sensor_physical")


def _exclude_and_resolve(site: Site, targets, sol: gls.Solution, points: list[FusedPoint]) -> None:
    """The optional extension of book_ch6-8 §5(a): an epoch rejected by D3 or D2 is solved again
    without its most suspect observation when redundancy allows (ν ≥ 1 after it); if every check
    then passes the point is published as `degraded`, naming what was excluded and why. One
    batched solve for all such epochs. Off by default, and refused with dof_mode = "book"."""
    redo = []
    for b, p in enumerate(points):
        if p.verdict != "rejected" or p.x is None:
            continue
        failed = {c.name for c in p.checks if not c.passed and c.name not in advisory(site.diagnostics)}
        if not failed or not failed <= set(EXCLUDABLE):
            continue
        job = targets[b][2]
        k = suspect(job, _row_residuals(sol, b, job))
        rest = job[:k] + job[k + 1 :]
        if sum(len(o.components) for o in rest) - 3 < 1:
            continue
        redo.append((b, k, rest))
    if not redo:
        return
    sol2 = gls.solve(build_batch(site, [rest for _, _, rest in redo]))
    for j, (b, k, rest) in enumerate(redo):
        _, target, job, t0 = targets[b]
        p2 = _point(site, target, rest, t0, sol2, j)
        if p2.verdict != "accepted":
            continue
        was = [c for c in points[b].checks if not c.passed and c.name in EXCLUDABLE]
        o = job[k]
        note = Check(
            "excluded",
            float(_row_residuals(sol, b, job)[k]),
            None,
            site.diagnostics.alpha,
            None,
            True,
            [o.sensor],
            f"{o.kind} observation seq {o.seq} of {o.sensor} excluded after "
            + ", ".join(f"{c.name} {c.statistic:.4g} > {c.threshold:.4g}" for c in was)
            + "; re-solved",
        )
        p2.checks.append(note)
        p2.verdict = "degraded"
        points[b] = p2


def _competitive(site: Site, targets) -> list[FusedPoint]:
    """Seed 000 eqs. 9–11: each system (the site's `system`) localises alone with its own
    covariance, then the GLS of those positions; systems that cannot localise alone are named."""
    sub_jobs: list[list[Observation]] = []
    owner: list[tuple[int, str]] = []
    for k, (_, _, job, _) in enumerate(targets):
        systems: dict[str, list[Observation]] = {}
        for o in job:
            systems.setdefault(site.sensors[o.sensor].system, []).append(o)
        for name, obs in sorted(systems.items()):
            sub_jobs.append(obs)
            owner.append((k, name))
    sol = _solve_with_poses(site, sub_jobs) if sub_jobs else None
    per_target: list[list[tuple[str, int, bool]]] = [[] for _ in targets]
    for j, (k, name) in enumerate(owner):
        assert sol is not None  # owner is not empty: there were systems to solve
        ok = observability(sub_jobs[j], str(sol.status[j])).passed
        per_target[k].append((name, j, ok))
    out = []
    for k, (_, target, job, t0) in enumerate(targets):
        good = [j for _, j, ok in per_target[k] if ok]
        failed = [name for name, _, ok in per_target[k] if not ok]
        used = sorted({o.sensor for j in good for o in sub_jobs[j]})
        check = Check(
            "competitive_systems",
            float(len(good)),
            1.0,
            None,
            None,
            bool(good),
            failed,
            "" if not failed else f"cannot localise alone: {', '.join(failed)}",
        )
        base = {
            "site": site.name,
            "target": target,
            "t_ns": _mean_t(job, t0),
            "method": "competitive",
            "sensors": used,
            "n_obs": sum(len(sub_jobs[j]) for j in good),
        }
        if not good:
            out.append(
                FusedPoint(
                    x=None,
                    cov=None,
                    dof=0,
                    chi2=None,
                    s0=None,
                    iterations=0,
                    verdict="rejected",
                    checks=[check],
                    **base,
                )
            )
            continue
        assert sol is not None  # good is not empty: some system was solved
        xg, cg, chi2g, _ = gls.combine_competitive(
            sol.x[good][None], sol.cov[good][None], np.ones((1, len(good)), bool)
        )
        x, cov, chi2 = xg[0], cg[0], float(chi2g[0])
        dof = 3 * (len(good) - 1)
        checks = [check]
        if dof > 0:
            checks.append(energy_check(chi2, dof + 3, site.diagnostics.alpha, "redundancy", 3))
        out.append(
            FusedPoint(
                x=x,
                cov=cov,
                dof=dof,
                chi2=chi2,
                s0=float(np.sqrt(chi2 / dof)) if dof else None,
                iterations=int(sol.iterations[good].max()),
                verdict="accepted" if all(c.passed for c in checks) else "rejected",
                checks=checks,
                **base,
            )
        )
    return out


def _unlabelled(site: Site, ep: Epoch, problems: list[str]) -> list[FusedPoint]:
    """Camera blobs without a target (book §3.3.3): views per camera, epipolar matching, then
    each matched marker triangulated and checked. Points are named `blob-<k>` in the order of
    their x coordinate; identities across epochs are for a tracker to keep."""
    by_cam: dict[str, list[Observation]] = {}
    for o in _usable(site, ep.observations, problems):
        if o.kind == "angles":
            by_cam.setdefault(o.sensor, []).append(o)
    views, index = [], []
    for cam, obs in sorted(by_cam.items()):
        s = site.sensors[cam]
        views.append(
            View(
                cam,
                s.position,
                s.R,
                np.array([[o.values["theta"], o.values["phi"]] for o in obs]),
                np.array([o.cov for o in obs]),
            )
        )
        index.append(obs)
    matches = match_blobs(views, alpha=site.diagnostics.alpha) if len(views) >= 2 else []
    matches = sorted((m for m in matches if m.x is not None), key=lambda m: tuple(m.x if m.x is not None else ()))
    out = []
    for k, m in enumerate(matches):
        obs = [index[vi][bj] for vi, bj in m.views]
        check = Check("triangulation_residual", m.chi2, None, site.diagnostics.alpha, m.dof, m.accepted)
        out.append(
            FusedPoint(
                site=site.name,
                target=f"blob-{k + 1}",
                t_ns=_mean_t(obs, ep.t_first_ns),
                x=m.x,
                cov=m.cov,
                method="cooperative",
                sensors=sorted({o.sensor for o in obs}),
                n_obs=len(obs),
                dof=m.dof,
                chi2=m.chi2,
                s0=float(np.sqrt(m.chi2 / m.dof)) if m.dof > 0 else None,
                iterations=0,
                verdict="accepted" if m.accepted else "rejected",
                checks=[check],
            )
        )
    if not matches:
        problems.append(f"{sum(map(len, index))} unlabelled blob(s) in {len(views)} camera(s) matched no marker")
    return out


def _mean_t(job: list[Observation], default: int) -> int:
    return mean_ns(o.t_ns for o in job) if job else default


def _tip_point(site: Site, probe, pa: FusedPoint, pb: FusedPoint, method: str) -> FusedPoint:
    """V by book eq. 3.6 with Σ_V by eq. 8.86, and the probe-length check of book §6.4."""
    inherited = [
        Check(f"{c.name}:{pt.target}", c.statistic, c.threshold, c.alpha, c.dof, c.passed, c.offending, c.detail)
        for pt in (pa, pb)
        for c in pt.checks
        if not c.passed
    ]
    base = {
        "site": site.name,
        "target": probe.tip,
        "t_ns": (pa.t_ns + pb.t_ns) // 2,
        "method": method,
        "sensors": sorted(set(pa.sensors) | set(pb.sensors)),
        "n_obs": pa.n_obs + pb.n_obs,
        "dof": pa.dof + pb.dof,
        "iterations": max(pa.iterations, pb.iterations),
    }
    if pa.x is None or pb.x is None or pa.cov is None or pb.cov is None:
        missing = Check(
            "tip_inputs",
            None,
            None,
            None,
            None,
            False,
            [p.target for p in (pa, pb) if p.x is None],
            "a probe target was not localised",
        )
        return FusedPoint(
            x=None, cov=None, chi2=None, s0=None, verdict="rejected", checks=[missing, *inherited], **base
        )
    V, cov_V = probe_tip(
        pa.x, pb.x, joint_cov(pa.cov, pb.cov), probe.d_AV, probe.d_AB, probe.sigma_d_AV, probe.sigma_d_AB
    )
    sigma_AB = probe.sigma_AB or propagated_sigma_AB(pa.x, pb.x, pa.cov, pb.cov, probe.sigma_d_AB)
    length = probe_length_check(pa.x, pb.x, probe.d_AB, sigma_AB, site.diagnostics.alpha, probe.targets)
    checks = [length, *inherited]
    chi2 = (pa.chi2 or 0.0) + (pb.chi2 or 0.0)
    s0 = float(np.sqrt(chi2 / base["dof"])) if base["dof"] > 0 else None
    parts = (pa.verdict, pb.verdict)
    tip_verdict = (
        "rejected" if not length.passed or "rejected" in parts else "degraded" if "degraded" in parts else "accepted"
    )
    return FusedPoint(x=V, cov=cov_V, chi2=chi2, s0=s0, verdict=tip_verdict, checks=checks, **base)
