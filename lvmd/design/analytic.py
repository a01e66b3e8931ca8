"""Analytic mode of `lvmd design` (issue 6 item 4): each point's covariance, and the covariance
between points, predicted by the law of propagation of uncertainty (book ch. 8, eqs. 8.44–8.47 in
matrix form) instead of sampling the noise.

For a point seen by devices i ∈ V with the GLS rows r_i = n_iᵀ R_iᵀ (X − X0_i) (the n1/n2 angular
form of `lvmd.fusion.gls`, 2 rows per device, linear in X) and weights W (the weighting the
Monte Carlo uses), the estimate moves by δX = A e with A = (Cᵀ W C)⁻¹ Cᵀ W for row errors e:
- angular noise, independent per point and device: row covariance σ² diag(ρ² cos² φ, ρ²);
- a location error δX0_i of device i: e_i = −C_i δX0_i, shared by every point the device sees;
- an orientation error δ_i (small rotation in the device frame): e_i = n_i [l_i]_× δ_i, shared.
So Σ_jk = δ_jk A_j S_ang A_jᵀ + Σ_i G_ji P_i G_kiᵀ with G_ji = A_j[:, rows of i]·[−C_i | n_i[l_i]_×]
and P_i = diag(σ_loc² I, σ_ori² I); a distance's variance is uᵀ(Σ_jj + Σ_kk − Σ_jk − Σ_kj)u with u
the unit vector from k to j. The layouts and points are still drawn at random (the geometry is what
is studied); no measurement noise is drawn.
"""

from __future__ import annotations

import math

import numpy as np

from lvmd.design.seed001 import Result, Study, cost_per_m2, grid
from lvmd.fusion.gls import angle_normals
from lvmd.geometry import cartesian_to_spherical, rotation


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]_× for (…, 3) vectors."""
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def predict(study: Study, config: int, s: float, p_a: float | tuple[float, ...], rng: np.random.Generator) -> Result:
    """Like `seed001.simulate`, with σ_d and the position errors predicted (μ_P reported as the
    mean predicted RMS error √tr Σ_jj)."""
    if len(study.types) != 2 or any(t.kind != "angles" for t in study.types):
        raise ValueError(
            "the analytic mode covers two types of angular devices (seed 001's networks); "
            "use the Monte Carlo for other mixes"
        )
    if isinstance(p_a, tuple):
        raise ValueError("the analytic mode takes p_a levels, not [study] shares; use the Monte Carlo")
    pos = grid(study, s)
    n_dev = len(pos)
    n_a = round(p_a * n_dev)
    ta, tb = study.types
    R_down = rotation(math.pi, 0.0, 0.0)
    var_d, rms_p = [], []
    covered = covered3 = 0
    for _ in range(study.reps):
        is_a = np.zeros(n_dev, bool)
        is_a[rng.choice(n_dev, n_a, replace=False)] = True
        sig_loc = np.where(is_a, ta.sigma_location_m, tb.sigma_location_m)
        sig_ori = np.radians(np.where(is_a, ta.sigma_orientation_deg, tb.sigma_orientation_deg))
        sig_ang = np.radians(np.where(is_a, ta.sigma_angle_deg, tb.sigma_angle_deg))
        phi_min = np.radians(np.where(is_a, ta.phi_min_deg, tb.phi_min_deg))
        d_max = np.where(is_a, ta.d_max_m, tb.d_max_m)
        kappa = rng.uniform(-math.pi, math.pi, n_dev)
        R = np.stack([R_down @ rotation(0.0, 0.0, k) for k in kappa])
        P = rng.uniform([0, 0, 0], [*study.area_m, study.height_m], (study.points, 3))
        loc = np.einsum("nji,mnj->mni", R, P[:, None, :] - pos[None])
        d, th, ph = cartesian_to_spherical(loc)
        seen = (d <= d_max) & (ph >= phi_min)
        n_seen = seen.sum(1)
        covered3 += int((n_seen >= 3).sum())
        ok = n_seen >= study.min_devices
        covered += int(ok.sum())
        if ok.sum() < 2:
            continue
        idx = np.nonzero(ok)[0]
        Na = int(n_seen[idx].max())
        cams = np.argsort(~seen[idx], axis=1, kind="stable")[:, :Na]  # (m, Na)
        mask = (np.arange(Na)[None] < n_seen[idx, None]).astype(float)
        rows = idx[:, None]
        rho, phi, lcl = d[rows, cams], ph[rows, cams], loc[rows, cams]  # (m, Na), (m, Na, 3)
        n = angle_normals(th[rows, cams], phi)  # (m, Na, 2, 3) local
        C = np.einsum("mnij,mnkj->mnik", n, R[cams])  # n Rᵀ: (m, Na, 2, 3)
        sa2 = sig_ang[cams] ** 2
        S_ang = np.zeros((*rho.shape, 2, 2))
        S_ang[..., 0, 0] = sa2 * (rho * np.cos(phi)) ** 2
        S_ang[..., 1, 1] = sa2 * rho**2
        S_used = S_ang.copy()
        if study.weighting == "pose":
            extra = sig_loc[cams] ** 2 + (sig_ori[cams] * rho) ** 2
            S_used[..., 0, 0] += extra
            S_used[..., 1, 1] += extra
        S_used[mask == 0] = np.eye(2)
        W = np.linalg.inv(S_used) * mask[..., None, None]
        m = len(idx)
        CtW = np.einsum("mnri,mnrs->mnis", C, W)  # (m, Na, 3, 2)
        N = np.einsum("mnis,mnsj->mij", CtW, C)
        A4 = np.einsum("mij,mnjs->mins", np.linalg.inv(N), CtW)  # (m, 3, Na, 2)
        Sig = np.einsum("mink,mnkl,mjnl->mij", A4, S_ang, A4)  # angular part (m, 3, 3)
        # pose sensitivities G_ji (3 × 6) scattered onto the devices, scaled by the pose σ
        Bpose = np.concatenate([-C, np.einsum("mnki,mnij->mnkj", n, _skew(lcl))], axis=-1)  # (m, Na, 2, 6)
        G = np.einsum("mink,mnkq->mniq", A4, Bpose) * mask[:, :, None, None]  # (m, Na, 3, 6)
        sd = np.concatenate([np.repeat(sig_loc[:, None], 3, 1), np.repeat(sig_ori[:, None], 3, 1)], 1)
        G = G * sd[cams][:, :, None, :]
        Gd = np.zeros((m, n_dev, 3, 6))
        np.add.at(Gd, (np.repeat(np.arange(m), Na), cams.ravel()), G.reshape(m * Na, 3, 6))
        M2 = Gd.transpose(0, 2, 1, 3).reshape(3 * m, 6 * n_dev)
        cross = (M2 @ M2.T).reshape(m, 3, m, 3).transpose(0, 2, 1, 3)  # Σ_jk from shared poses
        full_jj = Sig + cross[np.arange(m), np.arange(m)]
        rms_p.append(np.sqrt(np.trace(full_jj, axis1=1, axis2=2)))
        X = P[idx]
        j, k = np.triu_indices(m, 1)
        u = X[j] - X[k]
        u /= np.linalg.norm(u, axis=1)[:, None]
        cov_diff = full_jj[j] + full_jj[k] - cross[j, k] - cross[k, j]
        var_d.append(np.einsum("pi,pij,pj->p", u, cov_diff, u))
    vd = np.concatenate(var_d) if var_d else np.zeros(0)
    rp = np.concatenate(rms_p) if rms_p else np.zeros(0)
    total = study.reps * study.points
    return Result(
        config,
        1 / s**2,
        s,
        p_a,
        cost_per_m2(study, s, p_a),
        100.0 * covered / total,
        100.0 * covered3 / total,
        0.0,
        1e3 * float(np.sqrt(vd.mean())) if len(vd) else float("nan"),
        1e3 * float(rp.mean()) if len(rp) else float("nan"),
        float("nan"),
        len(rp),
        len(vd),
        {"mode": "analytic", "weighting": study.weighting},
    )
