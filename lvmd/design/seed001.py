"""Seed 001's network-design Monte Carlo for triangulation networks (Maisano & Mastrogiacomo 2015,
§3.1, pseudo-code §3.1.4), on the fusion engine's batched GLS (`lvmd.fusion.gls`).

Per configuration (density δ = 1/s², eq. 20; share of type-A devices p_A, eq. 21):
- R repositionings: type-A and B devices assigned at random to the centres of the square meshes of
  side s over the floor area, all facing down from the ceiling height; each device's location and
  orientation distorted by its calibration σ (eqs. 23–24): the solver uses the distorted poses,
  the angles are measured from the true ones;
- M points uniform in the measurement volume; a device sees a point inside its range: a cone
  about its optical axis with elevation ≥ φ_min, and distance ≤ d_max (seed 001 Fig. 6);
- points seen by at least `min_devices` devices are localised from the devices' angles, distorted
  by their σ_θ = σ_φ (eqs. 25–26), by the GLS with the angular weights (eq. 18);
- statistics: coverage Cvg (eq. 29), μ_P, σ_P of the position errors (eqs. 27, 30), μ_d, σ_d of the
  errors of every distance between two localised points of a repositioning (eqs. 31–32), and the
  cost per m² (eq. 22).
Every repositioning's points are solved in one batched call.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from lvmd.fusion import gls
from lvmd.geometry import cartesian_to_spherical, rotation


@dataclass
class DeviceType:
    """One device type of seed 001 §3.1.2 (Table 1 for the preset). Angles in degrees, lengths in m."""

    name: str
    sigma_angle_deg: float  # σ_θ = σ_φ (eq. 26)
    sigma_location_m: float  # σ_X0 = σ_Y0 = σ_Z0 (eq. 24)
    sigma_orientation_deg: float  # σ_ω = σ_φ = σ_κ (eq. 24)
    phi_min_deg: float  # range: elevation ≥ φ_min in the device frame
    d_max_m: float
    cost: float  # € per device
    kind: str = "angles"  # "angles" (cameras, R-LAT), "distance" (ultrasound), "hybrid" (trackers)
    sigma_distance_m: float = 0.0  # σ_d of distance and hybrid devices
    phi_max_deg: float = 90.0  # range: elevation ≤ φ_max


@dataclass
class Study:
    """The whole design study: volume, device types, levels and Monte Carlo sizes."""

    area_m: tuple[float, float] = (15.0, 15.0)
    height_m: float = 3.0  # points uniform in [0, height] above the floor
    mount_height_m: float = 4.5  # ceiling cameras, facing down
    types: tuple[DeviceType, ...] = ()  # two, or more with `shares`
    spacings_m: tuple[float, ...] = ()
    p_a: tuple[float, ...] = ()  # share of type-A devices (first type), two types
    #: mix levels for any number of types: each a share per type summing to 1 (instead of p_a)
    shares: tuple[tuple[float, ...], ...] = ()
    reps: int = 200
    points: int = 100
    min_devices: int = 2  # coverage rule: N ≥ 2 (seed 001 §3.1.3); 3 is measured beside it
    seed: int = 1
    #: "angles": the paper's GLS weights from σ_θ only (eq. 18); "pose": the angles' covariance
    #: also carries the devices' calibration σ (issue 6 item 4, see `pose_angle_cov`)
    weighting: str = "angles"
    #: "mc": seed 001's Monte Carlo; "analytic": the law of propagation (`lvmd.design.analytic`)
    mode: str = "mc"

    def configurations(self) -> list[tuple[int, float, float | tuple[float, ...]]]:
        """(config no., s, p_A or shares) in seed 001 Table A.1's order: δ descending, then p_A descending."""
        out, k = [], 1
        mixes: list[float | tuple[float, ...]] = (
            [tuple(m) for m in self.shares] if self.shares else sorted(self.p_a, reverse=True)
        )
        for s in sorted(self.spacings_m):
            for p in mixes:
                out.append((k, s, p))
                k += 1
        return out

    def shares_of(self, mix) -> tuple[float, ...]:
        """Shares per type of a mix level (p_A for two types, or a tuple)."""
        if isinstance(mix, (tuple, list)):
            if len(mix) != len(self.types) or abs(sum(mix) - 1.0) > 1e-9 or min(mix) < 0:
                raise ValueError(f"mix {mix}: expected {len(self.types)} shares ≥ 0 summing to 1")
            return tuple(float(x) for x in mix)
        if len(self.types) != 2:
            raise ValueError("p_a levels need exactly two device types; give `shares` for more")
        return (float(mix), 1.0 - float(mix))


def seed001_preset() -> Study:
    """Seed 001 §3.2.2 and Table 1: type A Hitachi, type B PixArt/Wii Remote on a 4.5 m ceiling over
    15 × 15 × 3 m; 14 spacings × 10 mixes, R = 200, M = 100."""
    a = DeviceType("A (Hitachi)", 0.02, 0.08e-3, 0.02, 40.0, 8.0, 350.0)
    b = DeviceType("B (PixArt/Wii Remote)", 0.3, 1.1e-3, 0.1, 45.0, 6.0, 40.0)
    return Study(
        types=(a, b), spacings_m=tuple(0.75 + 0.25 * k for k in range(14)), p_a=tuple(0.025 * k for k in range(10))
    )


def grid(study: Study, s: float) -> np.ndarray:
    """Device positions at the centres of square meshes of side s, centred on the floor area."""
    axes = []
    for L in study.area_m:
        n = max(1, round(L / s))
        axes.append(L / 2 + (np.arange(n) - (n - 1) / 2) * s)
    X, Y = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, study.mount_height_m)])


@dataclass
class Result:
    config: int
    delta: float
    s: float
    pA: float
    cost: float  # € per m², eq. 22
    Cvg: float  # with N ≥ min_devices, %
    Cvg3: float  # with N ≥ 3, % (seed 001's table may fit this better)
    mu_d: float  # mm
    sigma_d: float
    mu_P: float
    sigma_P: float
    n_points: int
    n_distances: int
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def pose_angle_cov(
    sig_ang: np.ndarray, sig_loc: np.ndarray, sig_ori: np.ndarray, rho: np.ndarray, phi: np.ndarray
) -> np.ndarray:
    """(…, 2, 2) covariance of (θ, φ) that also carries the device's pose uncertainty, to first
    order. A location error δX0 moves the line of sight sideways by δX0 (σ_loc² per normal
    direction), a small rotation δω by δω × x (σ_ori²·ρ² per normal direction); in the GLS's
    n1/n2 rows (metres, ≈ diag(ρ cos φ, ρ)·(δθ, δφ)) both add (σ_loc² + σ_ori² ρ²)·I, i.e. in angles
    σ_φ² += σ_ori² + σ_loc²/ρ² and σ_θ² += the same / cos² φ."""
    extra = sig_ori**2 + (sig_loc / rho) ** 2
    c = np.maximum(np.cos(phi), 1e-9)
    out = np.zeros((*np.shape(rho), 2, 2))
    out[..., 0, 0] = sig_ang**2 + extra / c**2
    out[..., 1, 1] = sig_ang**2 + extra
    return out


def cost_per_m2(study: Study, s: float, mix) -> float:
    """Seed 001 eq. 22: c = [p_A C_A + (1 − p_A) C_B]·δ (Σ_k p_k C_k·δ for more types)."""
    return sum(p * t.cost for p, t in zip(study.shares_of(mix), study.types, strict=True)) / s**2


def _counts(shares, n: int) -> np.ndarray:
    """Devices per type: the shares of n rounded so that they sum to n (largest remainder)."""
    raw = np.asarray(shares) * n
    c = np.floor(raw).astype(int)
    c[np.argsort(c - raw)[: n - c.sum()]] += 1
    return c


def _batch(study: Study, idx, seen, kind, X0_hat, R_hat, spherical, sigmas, rng: np.random.Generator) -> gls.ObsBatch:
    """The GLS batch of the covered points `idx`: each point's visible devices of each kind (stable
    order, padded and masked), observing the true (d, θ, φ) plus their noise (seed 001 eqs. 3, 23),
    weighted by the angles alone (eq. 18) or also the devices' calibration σ (`weighting = "pose"`)."""
    d, th, ph = spherical
    sig_loc, sig_ori, sig_ang, sig_dst = sigmas
    rows = idx[:, None]
    sel = {k: seen[idx] & (kind == k)[None] for k in ("distance", "angles", "hybrid")}
    cnt = {k: v.sum(1) for k, v in sel.items()}
    N = {k: int(v.max()) for k, v in cnt.items()}
    # each point's visible devices of a kind first (stable order), padded and masked
    cams = {k: np.argsort(~sel[k], axis=1, kind="stable")[:, : N[k]] for k in sel}
    mask = {k: np.arange(N[k])[None] < cnt[k][:, None] for k in sel}
    b = gls.ObsBatch.allocate(len(idx), N["distance"], N["angles"], N["hybrid"])
    if N["angles"]:
        c = cams["angles"]
        b.a_pos[:] = X0_hat[c]
        b.a_R[:] = R_hat[c]
        sa = sig_ang[c]
        b.a_val[..., 0] = th[rows, c] + rng.normal(0, 1, sa.shape) * sa
        b.a_val[..., 1] = ph[rows, c] + rng.normal(0, 1, sa.shape) * sa
        if study.weighting == "pose":
            b.a_cov[:] = pose_angle_cov(sa, sig_loc[c], sig_ori[c], d[rows, c], ph[rows, c])
        else:
            b.a_cov[:] = np.eye(2) * (sa**2)[..., None, None]
        b.a_mask[:] = mask["angles"]
    if N["distance"]:
        c = cams["distance"]
        sd = sig_dst[c]
        b.d_pos[:] = X0_hat[c]
        b.d_val[:] = d[rows, c] + rng.normal(0, 1, sd.shape) * sd
        b.d_var[:] = sd**2 + (sig_loc[c] ** 2 if study.weighting == "pose" else 0.0)
        b.d_front[:] = R_hat[c][..., :, 2]
        b.d_mask[:] = mask["distance"]
    if N["hybrid"]:
        c = cams["hybrid"]
        sd, sa = sig_dst[c], sig_ang[c]
        b.h_pos[:] = X0_hat[c]
        b.h_R[:] = R_hat[c]
        b.h_val[..., 0] = d[rows, c] + rng.normal(0, 1, sd.shape) * sd
        b.h_val[..., 1] = th[rows, c] + rng.normal(0, 1, sa.shape) * sa
        b.h_val[..., 2] = ph[rows, c] + rng.normal(0, 1, sa.shape) * sa
        cov = np.zeros((*sd.shape, 3, 3))
        if study.weighting == "pose":
            cov[..., 1:, 1:] = pose_angle_cov(sa, sig_loc[c], sig_ori[c], d[rows, c], ph[rows, c])
            cov[..., 0, 0] = sd**2 + sig_loc[c] ** 2
        else:
            cov[..., 0, 0], cov[..., 1, 1], cov[..., 2, 2] = sd**2, sa**2, sa**2
        b.h_cov[:] = np.where(mask["hybrid"][..., None, None], cov, np.eye(3))
        b.h_mask[:] = mask["hybrid"]
    return b


def simulate(study: Study, config: int, s: float, mix, rng: np.random.Generator) -> Result:
    """One configuration: R repositionings × M points (see the module docstring). Devices of every
    kind observe what they see (angles, distances, or both) and each point is solved by the
    cooperative GLS of all of them (seed 000; issue 6 item 4)."""
    shares = study.shares_of(mix)
    pos = grid(study, s)
    n_dev = len(pos)
    types = study.types
    col = {
        f: np.array([getattr(t, f) for t in types], float)
        for f in (
            "sigma_location_m",
            "sigma_orientation_deg",
            "sigma_angle_deg",
            "phi_min_deg",
            "phi_max_deg",
            "d_max_m",
            "sigma_distance_m",
        )
    }
    kinds = np.array([t.kind for t in types])
    R_down = rotation(math.pi, 0.0, 0.0)  # local z down: the optical axis (DESIGN.md §7)
    eps_p, eps_d, nees = [], [], []
    covered = covered3 = 0
    for _ in range(study.reps):
        if len(types) == 2:
            t_idx = np.ones(n_dev, int)
            t_idx[rng.choice(n_dev, round(shares[0] * n_dev), replace=False)] = 0
        else:
            t_idx = rng.permutation(np.repeat(np.arange(len(types)), _counts(shares, n_dev)))
        sig_loc = col["sigma_location_m"][t_idx]
        sig_ori = np.radians(col["sigma_orientation_deg"][t_idx])
        sig_ang = np.radians(col["sigma_angle_deg"][t_idx])
        sig_dst = col["sigma_distance_m"][t_idx]
        phi_min, phi_max = np.radians(col["phi_min_deg"][t_idx]), np.radians(col["phi_max_deg"][t_idx])
        d_max = col["d_max_m"][t_idx]
        kind = kinds[t_idx]
        kappa = rng.uniform(-math.pi, math.pi, n_dev)
        R_true = np.stack([R_down @ rotation(0.0, 0.0, k) for k in kappa])
        # eq. 23: the poses the solver believes (calibrated) = truth + calibration errors
        X0_hat = pos + rng.normal(0, 1, pos.shape) * sig_loc[:, None]
        d_ang = rng.normal(0, 1, (n_dev, 3)) * sig_ori[:, None]
        R_hat = np.stack([R_true[i] @ rotation(*d_ang[i]) for i in range(n_dev)])
        P = rng.uniform([0, 0, 0], [*study.area_m, study.height_m], (study.points, 3))
        # true angles of every point in every device's true frame (eq. 3)
        loc = np.einsum("nji,mnj->mni", R_true, P[:, None, :] - pos[None])
        d, th, ph = cartesian_to_spherical(loc)
        seen = (d <= d_max) & (ph >= phi_min) & (ph <= phi_max)
        n_seen = seen.sum(1)
        covered3 += int((n_seen >= 3).sum())
        ok = n_seen >= study.min_devices
        covered += int(ok.sum())
        if not ok.any():
            continue
        idx = np.nonzero(ok)[0]
        b = _batch(study, idx, seen, kind, X0_hat, R_hat, (d, th, ph), (sig_loc, sig_ori, sig_ang, sig_dst), rng)
        sol = gls.solve(b)
        good = sol.ok
        X_est, X_true = sol.x[good], P[idx[good]]
        eps_p.append(np.linalg.norm(X_est - X_true, axis=1))
        e = X_est - X_true
        nees.append(np.einsum("bi,bij,bj->b", e, np.linalg.inv(sol.cov[good]), e))
        iu = np.triu_indices(len(X_est), 1)
        d_est = np.linalg.norm(X_est[:, None] - X_est[None], axis=-1)[iu]
        d_true = np.linalg.norm(X_true[:, None] - X_true[None], axis=-1)[iu]
        eps_d.append(d_est - d_true)
    ep = np.concatenate(eps_p) if eps_p else np.zeros(0)
    ed = np.concatenate(eps_d) if eps_d else np.zeros(0)
    total = study.reps * study.points
    return Result(
        config,
        1 / s**2,
        s,
        shares[0],
        cost_per_m2(study, s, mix),
        100.0 * covered / total,
        100.0 * covered3 / total,
        1e3 * float(ed.mean()) if len(ed) else float("nan"),
        1e3 * float(ed.std(ddof=1)) if len(ed) > 1 else float("nan"),
        1e3 * float(ep.mean()) if len(ep) else float("nan"),
        1e3 * float(ep.std(ddof=1)) if len(ep) > 1 else float("nan"),
        len(ep),
        len(ed),
        {
            "nees_mean": float(np.concatenate(nees).mean()) if nees else float("nan"),
            "weighting": study.weighting,
            "shares": list(shares),
        },
    )


def layout_site(study: Study, result: Result, seed: int = 1, name: str = "design") -> dict:
    """One repositioning of a configuration as a site document (issue 6 item 6): every device a
    camera sensor facing down from the ceiling, its σ the type's angular σ, its `camera` table a
    1024 × 768 pinhole whose horizontal half-FOV is the type's cone half-angle (90° − φ_min) and
    whose pixel σ is the type's angular σ in pixels. `lvmd sim --scenario design --site-in` serves it."""
    rng = np.random.default_rng([seed, result.config])
    pos = grid(study, result.s)
    shares = result.extra.get("shares") or [result.pA, 1.0 - result.pA]
    t_idx = rng.permutation(np.repeat(np.arange(len(study.types)), _counts(shares, len(pos))))
    sensors = []
    for i, (p, k) in enumerate(zip(pos, t_idx, strict=True)):
        t = study.types[k]
        a = k == 0
        half = math.radians(90.0 - t.phi_min_deg)
        f = 512.0 / math.tan(half)
        sig = math.radians(t.sigma_angle_deg)
        if t.kind != "angles":
            sd = t.sigma_distance_m
            sensors.append(
                {
                    "id": f"dev-{i + 1:03d}",
                    "system": t.name,
                    "kind": t.kind,
                    "position": [float(v) for v in p],
                    "rotation": [math.pi, 0.0, 0.0],
                    "sigma": {
                        "d": sd,
                        "theta": math.radians(t.sigma_angle_deg) or 1e-6,
                        "phi": math.radians(t.sigma_angle_deg) or 1e-6,
                    },
                    "design": {"type": t.name, "phi_min_deg": t.phi_min_deg, "d_max_m": t.d_max_m},
                }
            )
            continue
        sensors.append(
            {
                "id": f"cam-{i + 1:03d}",
                "system": "A" if a else "B",
                "kind": "angles",
                "position": [float(v) for v in p],
                "rotation": [math.pi, 0.0, float(rng.uniform(-math.pi, math.pi))],
                "sigma": {"theta": sig, "phi": sig},
                "camera": {
                    "size": [1024, 768],
                    "f": [f, f],
                    "c": [512.0, 384.0],
                    "skew": 0.0,
                    "k": [0.0] * 5,
                    "sigma_px": max(sig * f, 0.05),
                },
                "design": {"type": t.name, "phi_min_deg": t.phi_min_deg, "d_max_m": t.d_max_m},
            }
        )
    return {
        "site": {"name": name, "epoch_window_s": 0.02},
        "design": {
            "config": result.config,
            "s_m": result.s,
            "pA": result.pA,
            "cost_per_m2": result.cost,
            "sigma_d_mm": result.sigma_d,
            "Cvg": result.Cvg,
            "volume_m": [*study.area_m, study.height_m],
        },
        "sensor": sensors,
    }
