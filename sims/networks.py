"""Random sensor networks and noisy observations of known points, straight into an ObsBatch: for
the solver's tests and benchmarks (benchmarks/fusion.py, scripts/seed000_tables.py).

Independent of the solver: the truth is generated from the forward model (DESIGN.md §4 angles),
the noise from each sensor's σ."""

from __future__ import annotations

import numpy as np

from lvmd.fusion.equations import ObsBatch
from lvmd.geometry import rotation


def random_sensors(rng, n: int, kind: str, room=20.0, height=(1.0, 2.0)):
    """Sensors around a room, local z up with random κ (like tripods; seed 000 §5.1)."""
    pos = np.column_stack([rng.uniform(0, room, n), rng.uniform(0, room, n), rng.uniform(*height, n)])
    R = np.stack([rotation(rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(-np.pi, np.pi)) for _ in range(n)])
    return {"kind": kind, "pos": pos, "R": R}


def observe(rng, sensors: list[dict], X: np.ndarray, sig_d=(1e-3, 0.0), sig_a=1e-4) -> ObsBatch:
    """B epochs (one point each, rows X) seen by every sensor; σ_d = a + b·d; σ_θ = σ_φ = sig_a."""
    B = len(X)
    d_s = [s for s in sensors if s["kind"] == "distance"]
    a_s = [s for s in sensors if s["kind"] == "angles"]
    h_s = [s for s in sensors if s["kind"] == "hybrid"]
    Nd, Na, Nh = (sum(len(s["pos"]) for s in g) for g in (d_s, a_s, h_s))
    b = ObsBatch.allocate(B, Nd, Na, Nh)

    def local(pos, R):
        return np.einsum("nji,bnj->bni", R, X[:, None, :] - pos[None])

    if Nd:
        pos = np.concatenate([s["pos"] for s in d_s])
        d = np.linalg.norm(X[:, None, :] - pos[None], axis=-1)
        sd = sig_d[0] + sig_d[1] * d
        b.d_pos[:] = pos
        b.d_val[:] = d + rng.normal(0, 1, d.shape) * sd
        b.d_var[:] = sd**2
        b.d_mask[:] = True
        b.d_front[:] = np.array([0, 0, -1.0])
    for kind, group, N, prefix in (("angles", a_s, Na, "a"), ("hybrid", h_s, Nh, "h")):
        if not N:
            continue
        pos = np.concatenate([s["pos"] for s in group])
        R = np.concatenate([s["R"] for s in group])
        loc = local(pos, R)
        rho = np.linalg.norm(loc, axis=-1)
        th = np.arctan2(loc[..., 1], loc[..., 0]) + rng.normal(0, sig_a, rho.shape)
        ph = np.arcsin(loc[..., 2] / rho) + rng.normal(0, sig_a, rho.shape)
        getattr(b, f"{prefix}_pos")[:] = pos
        getattr(b, f"{prefix}_R")[:] = R
        getattr(b, f"{prefix}_mask")[:] = True
        if kind == "angles":
            b.a_val[..., 0], b.a_val[..., 1] = th, ph
            b.a_cov[:] = np.eye(2) * sig_a**2
        else:
            sd = sig_d[0] + sig_d[1] * rho
            b.h_val[..., 0] = rho + rng.normal(0, 1, rho.shape) * sd
            b.h_val[..., 1], b.h_val[..., 2] = th, ph
            b.h_cov[:] = 0.0
            b.h_cov[..., 0, 0] = sd**2
            b.h_cov[..., 1, 1] = sig_a**2
            b.h_cov[..., 2, 2] = sig_a**2
    return b
