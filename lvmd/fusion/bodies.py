"""Rigid bodies live (issue 12 item 1): the 6-DoF pose of a `[[body]]` per epoch from every
observation of every one of its targets and its inclinometer, in one GLS, batched over epochs.

Unknowns per epoch: the body's pose (X_P, ω, φ, κ). Rows: each distance, angular and hybrid
observation of target k at X = R_P p_k + X_P (lvmd.fusion.rigid: the fusion's observation model with
its pose derivatives), and the inclinometer's (roll, pitch) of its frame R_P R_mount
(`equations.tilt_rows`, the specific force in the sensor's axes), each weighted by its own
covariance (MLPU at the current pose). Start: each target localised by the fusion's GLS, then a
rigid (Kabsch) fit of the body's coordinates; Levenberg–Marquardt per epoch from there, a trial
judged with the current weights. Outputs: the pose with its 6×6 covariance (N⁻¹, lvm.pose/1),
every target's point and the tip's, each with Σ = J Σ_pose Jᵀ, and the energy test (D3) with
dof = scalar equations − 6.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lvmd.diagnostics.checks import energy_check
from lvmd.fusion import gls
from lvmd.fusion.admission import SUPPORTED_KINDS
from lvmd.fusion.batch import build_batch
from lvmd.fusion.epochs import Epoch
from lvmd.fusion.equations import tilt_rows
from lvmd.fusion.rigid import axes, body_rows, rotations
from lvmd.geometry import angles_of, rigid_fit
from lvmd.model import Check, FusedPoint, Observation, dumps, mean_ns
from lvmd.site import BodyConfig, Site

POSE_SCHEMA = "lvm.pose/1"
MAX_ITER = 30


@dataclass
class BodyPose:
    """One `lvm.pose/1` sample: a rigid body's pose in an epoch (docs/wire-format.md)."""

    site: str
    body: str
    t_ns: int
    pose: np.ndarray | None  # x, y, z (m), ω, φ, κ (rad)
    cov: np.ndarray | None  # 6×6 in that order
    sensors: list[str]
    n_obs: int
    dof: int
    chi2: float | None
    iterations: int
    verdict: str
    checks: list[Check] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": POSE_SCHEMA,
            "site": self.site,
            "body": self.body,
            "t_ns": int(self.t_ns),
            "x": None if self.pose is None else [float(v) for v in self.pose[:3]],
            "rotation": None if self.pose is None else [float(v) for v in self.pose[3:]],
            "cov": None if self.cov is None else np.asarray(self.cov, float).tolist(),
            "sensors": self.sensors,
            "n_obs": self.n_obs,
            "dof": self.dof,
            "chi2": self.chi2,
            "iterations": self.iterations,
            "verdict": self.verdict,
            "checks": [c.to_dict() for c in self.checks],
        }

    def to_json(self) -> str:
        return dumps(self.to_dict())


def _pose_of_fit(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(x, y, z, ω, φ, κ) of the rigid motion taking body coordinates P onto points X."""
    R, t = rigid_fit(P, X)
    return np.concatenate([t, angles_of(R) if len(P) > 1 else np.zeros(3)])


def _start(site: Site, bodies: list[BodyConfig], epochs: list[Epoch]) -> tuple[np.ndarray, np.ndarray]:
    """Start poses (B, 6) and which epochs have one (at least one target localised)."""
    jobs, owner = [], []
    for i, ep in enumerate(epochs):
        for label in bodies[i].targets:
            job = [o for o in ep.observations if o.target == label and o.kind in SUPPORTED_KINDS]
            if job:
                jobs.append(job)
                owner.append((i, label))
    x0 = np.zeros((len(epochs), 6))
    have = np.zeros(len(epochs), bool)
    if not jobs:
        return x0, have
    sol = gls.solve(build_batch(site, jobs))
    for i in range(len(epochs)):
        ok = [k for k, (e, _) in enumerate(owner) if e == i and sol.ok[k]]
        if ok:
            P = np.array([bodies[i].targets[owner[k][1]] for k in ok])
            x0[i], have[i] = _pose_of_fit(P, sol.x[ok]), True
    return x0, have


@dataclass
class _Rows:
    """Every observation of the batch as arrays, by kind, with the epoch each belongs to."""

    kind: str
    epoch: np.ndarray
    val: np.ndarray
    cov: np.ndarray
    X0: np.ndarray
    sensor_angles: np.ndarray
    p: np.ndarray  # body coordinates of the target (unused for tilt)
    mount: np.ndarray  # tilt: the inclinometer's rotation in the body frame


def _gather(site: Site, bodies: list[BodyConfig], epochs: list[Epoch]) -> list[_Rows]:
    out = []
    for kind in (*SUPPORTED_KINDS, "tilt"):
        items = [(i, o) for i, ep in enumerate(epochs) for o in ep.observations if o.kind == kind]
        if not items:
            continue
        s = [site.sensors[o.sensor] for _, o in items]
        out.append(
            _Rows(
                kind,
                np.array([i for i, _ in items]),
                np.array([o.vector() for _, o in items]),
                np.array([np.asarray(o.cov, float) for _, o in items]),
                np.array([c.position for c in s]),
                np.array([c.rotation_angles for c in s]),
                np.array([bodies[i].targets.get(o.target or "", np.zeros(3)) for i, o in items]),
                np.array([bodies[i].tilt_rotation for i, _ in items]),
            )
        )
    return out


def _linearize(groups: list[_Rows], x: np.ndarray, chol: list[np.ndarray] | None = None):
    """Whitened residuals e (n,), Jacobians J (n, 6) of the predictions, epoch of each row, and
    the Cholesky factors used (the MLPU weights at x, unless `chol` holds earlier ones)."""
    es, Js, eps, used = [], [], [], []
    for k, g in enumerate(groups):
        Xp, ang = x[g.epoch, :3], x[g.epoch, 3:]
        if g.kind == "tilt":
            Rs = rotations(ang) @ rotations(g.mount)
            r, d_local = tilt_rows(g.val, Rs)  # d_local = ∂r/∂δ, δ a rotation in the sensor's axes
            # a rotation θ of the body in global axes is δ = R_sᵀ θ, and θ = W(α) δα
            J = np.concatenate([np.zeros((*r.shape, 3)), -d_local @ np.swapaxes(Rs, -1, -2) @ axes(ang)], axis=-1)
            S = g.cov
        else:
            rows = body_rows(g.kind, g.val, g.cov, g.X0, g.sensor_angles, Xp, ang, g.p)
            r, S = rows.r, rows.S
            J = np.concatenate([rows.d_station_pos, rows.d_station_ang], axis=-1)
        L = np.linalg.cholesky(S) if chol is None else chol[k]
        used.append(L)
        es.append(np.linalg.solve(L, r[..., None])[..., 0].reshape(-1))
        Js.append(np.linalg.solve(L, J).reshape(-1, 6))
        eps.append(np.repeat(g.epoch, r.shape[1]))
    return np.concatenate(es), np.concatenate(Js), np.concatenate(eps), used


def _normal(e, J, ep, B):
    N = np.zeros((B, 6, 6))
    g = np.zeros((B, 6))
    np.add.at(N, ep, J[:, :, None] * J[:, None, :])
    np.add.at(g, ep, J * e[:, None])
    c = np.zeros(B)
    np.add.at(c, ep, e * e)
    return N, g, c


def _solve(groups: list[_Rows], x: np.ndarray, active: np.ndarray):
    B = len(x)
    lam = np.full(B, 1e-3)
    e, J, ep, chol = _linearize(groups, x)
    N, g, cost = _normal(e, J, ep, B)
    it = np.zeros(B, int)
    done = ~active
    for _ in range(MAX_ITER):
        if done.all():
            break
        D = np.einsum("bii->bi", N)
        M = N + lam[:, None, None] * np.einsum("bi,ij->bij", np.maximum(D, 1e-300), np.eye(6))
        step = np.zeros((B, 6))
        live = ~done
        step[live] = np.linalg.solve(M[live], g[live][..., None])[..., 0]
        trial = x + step
        et, _, ept, _ = _linearize(groups, trial, chol)
        ct = np.zeros(B)
        np.add.at(ct, ept, et * et)
        better = live & (ct <= cost * (1 + 1e-12))
        x = np.where(better[:, None], trial, x)
        it += live
        lam = np.where(better, np.maximum(lam / 3, 1e-12), lam * 4)
        small = np.max(np.abs(step), axis=1) < 1e-12
        done |= (better & small) | (lam > 1e12)
        e, J, ep, chol = _linearize(groups, x)
        N, g, cost = _normal(e, J, ep, B)
    n_eq = np.bincount(ep, minlength=B)
    return x, N, cost, n_eq, it


def _point(site: Site, target: str, X: np.ndarray, cov: np.ndarray, pose: BodyPose) -> FusedPoint:
    return FusedPoint(
        site=site.name,
        target=target,
        t_ns=pose.t_ns,
        x=X,
        cov=cov,
        method="cooperative",
        sensors=pose.sensors,
        n_obs=pose.n_obs,
        dof=pose.dof,
        chi2=pose.chi2,
        s0=float(np.sqrt(pose.chi2 / pose.dof)) if pose.chi2 is not None and pose.dof > 0 else None,
        iterations=pose.iterations,
        verdict=pose.verdict,
        checks=pose.checks,
    )


def _carried(x: np.ndarray, cov: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A body-frame point p at pose x: R p + X_P and its covariance J Σ Jᵀ, J = [I, w_α × R p]."""
    Rp = rotations(x[3:]) @ p
    W = axes(x[3:])
    J = np.concatenate([np.eye(3), np.stack([np.cross(W[:, a], Rp) for a in range(3)], axis=-1)], axis=1)
    return Rp + x[:3], J @ cov @ J.T


def solve_bodies(site: Site, epochs: list[Epoch]) -> list[tuple[BodyPose, list[FusedPoint]]]:
    """Each body epoch's pose, its targets' points and its tip (module docstring), in order."""
    if not epochs:
        return []
    bodies = [site.bodies[ep.group] for ep in epochs]
    x0, have = _start(site, bodies, epochs)
    groups = _gather(site, bodies, epochs)
    x, N, chi2, n_eq, iters = _solve(groups, x0, have)
    out = []
    for i, ep in enumerate(epochs):
        obs: list[Observation] = ep.observations
        ev = np.linalg.eigvalsh(N[i]) if have[i] else np.zeros(6)
        ok = bool(have[i] and ev[0] > ev[-1] * 1e-14 and n_eq[i] >= 6)
        checks = []
        if ok:
            checks.append(energy_check(float(chi2[i]), int(n_eq[i]), site.diagnostics.alpha, "redundancy", 6))
        else:
            checks.append(
                Check("observability", float(n_eq[i]), 6.0, None, None, False, [], "the body's pose is not determined")
            )
        verdict = "accepted" if all(c.passed for c in checks) else "rejected"
        cov = np.linalg.inv(N[i]) if ok else None
        pose = BodyPose(
            site=site.name,
            body=ep.group,
            t_ns=mean_ns([o.t_ns for o in obs]),
            pose=x[i] if ok else None,
            cov=cov,
            sensors=sorted({o.sensor for o in obs}),
            n_obs=len(obs),
            dof=int(n_eq[i]) - 6,
            chi2=float(chi2[i]) if ok else None,
            iterations=int(iters[i]),
            verdict=verdict,
            checks=checks,
        )
        points = []
        if ok and cov is not None:
            for label, p in bodies[i].targets.items():
                X, C = _carried(x[i], cov, p)
                points.append(_point(site, label, X, C, pose))
            tip = bodies[i].tip
            if tip:
                X, C = _carried(x[i], cov, bodies[i].tip_offset)
                points.append(_point(site, tip, X, C, pose))
        out.append((pose, points))
    return out
