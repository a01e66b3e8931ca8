"""The sensors' pose uncertainty carried into every fused point (issue 12 item 5): a calibrated
site gives each sensor a `pose_cov` (lvmd calibrate), and an observation's covariance becomes
    Σ_obs + G Σ_pose Gᵀ,    G = ∂(d, θ, φ)/∂(X0, ω, φ, κ) at the point,
the law of propagation of uncertainty for the pose as an input quantity (book §8.7; seed 003
§6.3: the fusion consumes the extrinsics with their covariances; seed 001's `pose` weighting does
the same for the design study). G is evaluated at a first solution and the epoch solved again
from it (first order, as the MLPU weights are).

With x = Rᵀ(X − X0) the local coordinates, ρ = ‖x‖, r = √(x² + y²):
    ∂d/∂x = xᵀ/ρ,  ∂θ/∂x = [−y, x, 0]/r²,  ∂φ/∂x = [−x z, −y z, r²]/(ρ² r),
    ∂x/∂X0 = −Rᵀ,  ∂x/∂α = Rᵀ ((X − X0) × w_α),  w_ω = e_x, w_φ = Rx(ω) e_y, w_κ = R e_z.
A distance does not depend on the sensor's orientation: its pose_cov is 3×3.
"""

from __future__ import annotations

import numpy as np

from lvmd.fusion.equations import ObsBatch
from lvmd.model import Observation
from lvmd.site import Site


def _axes_of(R: np.ndarray) -> np.ndarray:
    """(…, 3, 3): columns w_ω, w_φ, w_κ (module docstring) from R itself."""
    omega = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    W = np.zeros(R.shape)
    W[..., 0, 0] = 1.0
    W[..., 1, 1], W[..., 2, 1] = np.cos(omega), np.sin(omega)
    W[..., :, 2] = R[..., :, 2]
    return W


def _local_jacobian(loc: np.ndarray, kind: str) -> np.ndarray:
    """∂(d, θ, φ)/∂x (…, m, 3) for the kind's components."""
    lx, ly, lz = loc[..., 0], loc[..., 1], loc[..., 2]
    r2 = np.maximum(lx * lx + ly * ly, 1e-300)
    rho2 = r2 + lz * lz
    r, rho = np.sqrt(r2), np.sqrt(rho2)
    J = np.zeros((*loc.shape[:-1], 3, 3))
    J[..., 0, :] = loc / rho[..., None]
    J[..., 1, 0], J[..., 1, 1] = -ly / r2, lx / r2
    J[..., 2, 0], J[..., 2, 1], J[..., 2, 2] = -lx * lz / (rho2 * r), -ly * lz / (rho2 * r), r2 / (rho2 * r)
    return {"distance": J[..., :1, :], "angles": J[..., 1:, :], "hybrid": J}[kind]


def pose_jacobian(kind: str, X: np.ndarray, X0: np.ndarray, R: np.ndarray) -> np.ndarray:
    """G = ∂(measured components)/∂(X0, ω, φ, κ) (…, m, 6) at the point X (module docstring)."""
    v = X - X0
    loc = np.einsum("...ji,...j->...i", R, v)
    Jl = _local_jacobian(loc, kind)
    RT = np.swapaxes(R, -1, -2)
    W = _axes_of(R)
    d_ang = np.stack([(RT @ np.cross(v, W[..., :, a])[..., None])[..., 0] for a in range(3)], axis=-1)
    return np.concatenate([Jl @ -RT, Jl @ d_ang], axis=-1)


def _slots(site: Site, jobs: list[list[Observation]], b: ObsBatch) -> dict[str, np.ndarray]:
    """Each row slot's pose covariance (6×6; zero where the sensor has none), in build_batch's order."""
    out = {
        k: np.zeros((b.B, n, 6, 6))
        for k, n in (("d", b.d_mask.shape[1]), ("a", b.a_mask.shape[1]), ("h", b.h_mask.shape[1]))
    }
    for i, job in enumerate(jobs):
        k = {"d": 0, "a": 0, "h": 0}
        for o in job:
            slot = {"distance": "d", "angles": "a", "hybrid": "h"}[o.kind]
            pc = site.sensors[o.sensor].pose_cov
            if pc is not None:
                n = pc.shape[0]
                out[slot][i, k[slot], :n, :n] = pc
            k[slot] += 1
    return out


def inflated(site: Site, jobs: list[list[Observation]], b: ObsBatch, x: np.ndarray) -> ObsBatch:
    """A copy of `b` whose observation covariances include each sensor's pose_cov propagated at the
    points x (B, 3) (module docstring)."""
    P = _slots(site, jobs, b)
    out = ObsBatch(**{k: getattr(b, k).copy() for k in b.__dataclass_fields__})
    xb = x[:, None, :]
    if b.d_mask.shape[1]:
        R_none = np.broadcast_to(np.eye(3), (*b.d_pos.shape[:2], 3, 3))
        G = pose_jacobian("distance", np.broadcast_to(xb, b.d_pos.shape), b.d_pos, R_none)
        out.d_var = b.d_var + np.where(b.d_mask, (G @ P["d"] @ np.swapaxes(G, -1, -2))[..., 0, 0], 0.0)
    if b.a_mask.shape[1]:
        G = pose_jacobian("angles", np.broadcast_to(xb, b.a_pos.shape), b.a_pos, b.a_R)
        extra = G @ P["a"] @ np.swapaxes(G, -1, -2)
        out.a_cov = b.a_cov + np.where(b.a_mask[..., None, None], extra, 0.0)
    if b.h_mask.shape[1]:
        G = pose_jacobian("hybrid", np.broadcast_to(xb, b.h_pos.shape), b.h_pos, b.h_R)
        extra = G @ P["h"] @ np.swapaxes(G, -1, -2)
        out.h_cov = b.h_cov + np.where(b.h_mask[..., None, None], extra, 0.0)
    return out
