"""The observation model of the cooperative GLS (seed 000 §4.2): every observation kind as rows
in the unknown X, with their weights, batched over epochs. The one model the epoch solver
(`lvmd.fusion.gls`), the tracker (`lvmd.fusion.tracking`) and the correspondence
(`lvmd.fusion.correspondence`) use.

One epoch: unknown X (3); each observation is one block of equations in X:
One epoch: unknown X (3); each observation is one block of equations in X:
- distance (seed 000 eqs. 14–18): r = d̂ − ‖X − X0‖, Ω = 1/σ_d². (Eq. 15 squared, with its weight
  (2d σ_d)⁻² of eq. 33, has the same solution and covariance to first order; the unsquared form is
  better conditioned and is the one the book's §8.5 adjustment uses.)
- angular (seed 000 eqs. 19–24): with x = Rᵀ(X − X0) the local coordinates, the two rows
      n1·x = 0,  n1 = [sin θ̂, −cos θ̂, 0]
      n2·x = 0,  n2 = [cos θ̂ sin φ̂, sin θ̂ sin φ̂, −cos φ̂]
  n1 is seed 000 eq. 20's first row; n2 replaces its second row, which loses the elevation where
  cos θ = 0 (seed003_global_calibration.md §3.4: row 2 = cos θ (n2·x) + sin θ sin φ (n1·x), so the
  two forms agree wherever the paper's is defined). Ω = (J Σ_θφ Jᵀ)⁻¹ by the MLPU of seed 000 eqs.
  30–32, J = ∂(n1·x, n2·x)/∂(θ̂, φ̂) at the current X (≈ diag(ρ cos φ, ρ)).
- hybrid (seed 000 eqs. 25–27): Rᵀ X − Rᵀ X0 − t(d̂, θ̂, φ̂) = 0, Ω = (J35 Σ J35ᵀ)⁻¹ with J35 of eq. 35.

Batches (`ObsBatch`) hold B epochs with up to Nd distance, Na angular and Nh hybrid rows each
(masked padding); `System` evaluates residuals, Jacobians, weights and the normal equations of a
batch at given points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _empty(B: int, n: int, *tail: int) -> np.ndarray:
    return np.zeros((B, n, *tail))


@dataclass
class ObsBatch:
    """B epochs of observations in the global frame's sensor geometry (all SI)."""

    # distance rows
    d_pos: np.ndarray  # (B, Nd, 3)
    d_val: np.ndarray  # (B, Nd)
    d_var: np.ndarray  # (B, Nd)
    d_mask: np.ndarray  # (B, Nd) bool
    d_front: np.ndarray  # (B, Nd, 3) boresights, for the mirror choice of planar networks
    # angular rows
    a_pos: np.ndarray  # (B, Na, 3)
    a_R: np.ndarray  # (B, Na, 3, 3)
    a_val: np.ndarray  # (B, Na, 2) θ, φ
    a_cov: np.ndarray  # (B, Na, 2, 2)
    a_mask: np.ndarray
    # hybrid rows
    h_pos: np.ndarray  # (B, Nh, 3)
    h_R: np.ndarray  # (B, Nh, 3, 3)
    h_val: np.ndarray  # (B, Nh, 3) d, θ, φ
    h_cov: np.ndarray  # (B, Nh, 3, 3)
    h_mask: np.ndarray

    @property
    def B(self) -> int:
        return self.d_val.shape[0]

    @classmethod
    def allocate(cls, B: int, Nd: int, Na: int, Nh: int) -> ObsBatch:
        eye = np.broadcast_to(np.eye(3), (B, max(Na, 0), 3, 3)).copy()
        eyeh = np.broadcast_to(np.eye(3), (B, max(Nh, 0), 3, 3)).copy()
        return cls(
            d_pos=_empty(B, Nd, 3),
            d_val=np.ones((B, Nd)),
            d_var=np.ones((B, Nd)),
            d_mask=np.zeros((B, Nd), bool),
            d_front=_empty(B, Nd, 3),
            a_pos=_empty(B, Na, 3),
            a_R=eye,
            a_val=_empty(B, Na, 2),
            a_cov=np.broadcast_to(np.eye(2), (B, Na, 2, 2)).copy(),
            a_mask=np.zeros((B, Na), bool),
            h_pos=_empty(B, Nh, 3),
            h_R=eyeh,
            h_val=np.concatenate([np.ones((B, Nh, 1)), _empty(B, Nh, 2)], axis=2),
            h_cov=np.broadcast_to(np.eye(3), (B, Nh, 3, 3)).copy(),
            h_mask=np.zeros((B, Nh), bool),
        )

    def n_equations(self) -> np.ndarray:
        return self.d_mask.sum(1) + 2 * self.a_mask.sum(1) + 3 * self.h_mask.sum(1)

    def take(self, idx: np.ndarray) -> ObsBatch:
        return ObsBatch(**{k: getattr(self, k)[idx] for k in self.__dataclass_fields__})

    def restricted(self, d=None, a=None, h=None) -> ObsBatch:
        """The same epochs with only the given row slots of each kind (None: none of that kind),
        e.g. one system's sensors for competitive fusion."""
        out = ObsBatch(**{k: getattr(self, k) for k in self.__dataclass_fields__})
        for prefix, keep in (("d", d), ("a", a), ("h", h)):
            m = getattr(self, f"{prefix}_mask")
            sel = np.zeros(m.shape[1], bool)
            if keep is not None:
                sel[keep] = True
            setattr(out, f"{prefix}_mask", m & sel)
        return out


def angle_normals(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(…, 2, 3): n1, n2, the unit normals of the line of sight (see module docstring)."""
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    n = np.empty((*np.shape(theta), 2, 3))  # filled in place: np.stack costs ~15 µs on one observation
    n[..., 0, 0], n[..., 0, 1], n[..., 0, 2] = st, -ct, 0.0
    n[..., 1, 0], n[..., 1, 1], n[..., 1, 2] = ct * sp, st * sp, -cp
    return n


def line_of_sight(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit local direction of (θ, φ) (DESIGN.md §4)."""
    cp = np.cos(phi)
    u = np.empty((*np.shape(theta), 3))
    u[..., 0], u[..., 1], u[..., 2] = cp * np.cos(theta), cp * np.sin(theta), np.sin(phi)
    return u


def hybrid_jacobian(val: np.ndarray) -> np.ndarray:
    """∂t/∂(d, θ, φ) of seed 000 eq. 35 (…, 3, 3)."""
    d, th, ph = val[..., 0], val[..., 1], val[..., 2]
    ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    J = np.zeros((*val.shape[:-1], 3, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 0, 2] = cp * ct, -d * cp * st, -d * sp * ct
    J[..., 1, 0], J[..., 1, 1], J[..., 1, 2] = cp * st, d * cp * ct, -d * sp * st
    J[..., 2, 0], J[..., 2, 1], J[..., 2, 2] = sp, 0.0, d * cp
    return J


def _T(M: np.ndarray) -> np.ndarray:
    return np.swapaxes(M, -1, -2)


def distance_rows(d: np.ndarray, X0: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (seed 000 eqs. 14–18, unsquared): residual r = d̂ − ‖X − X0‖ (…) and the unit vector
    u = (X − X0)/‖X − X0‖ (…, 3), the row's Jacobian ∂‖X − X0‖/∂X. Its covariance is σ_d² itself."""
    diff = X - X0
    g = np.sqrt(np.einsum("...i,...i->...", diff, diff))
    return d - g, diff / np.where(g > 0, g, 1.0)[..., None]


def angle_rows(theta: np.ndarray, phi: np.ndarray, R: np.ndarray, X0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angular (seed 000 eqs. 19–24, n1/n2 form): the rows C = n Rᵀ (…, 2, 3) and q = C X0 (…, 2) of
    the linear equations C X = q; the residual at X is q − C X."""
    C = angle_normals(theta, phi) @ _T(R)
    return C, (C @ X0[..., None])[..., 0]


def angle_row_cov(
    theta: np.ndarray, phi: np.ndarray, R: np.ndarray, X0: np.ndarray, cov: np.ndarray, X: np.ndarray
) -> np.ndarray:
    """Covariance (…, 2, 2) of the two angular rows at X by the MLPU (seed 000 eqs. 30–32):
    J Σ_θφ Jᵀ with J = ∂(n1·x, n2·x)/∂(θ̂, φ̂), x = Rᵀ(X − X0) the local coordinates."""
    loc = (_T(R) @ (X - X0)[..., None])[..., 0]
    st, ct, sp, cp = np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi)
    lx, ly, lz = loc[..., 0], loc[..., 1], loc[..., 2]
    J = np.zeros((*np.shape(theta), 2, 2))
    J[..., 0, 0] = ct * lx + st * ly
    J[..., 1, 0] = -st * sp * lx + ct * sp * ly
    J[..., 1, 1] = ct * cp * lx + st * cp * ly + sp * lz
    # + (1e-12 m)²: keeps a point at a sensor's origin from dividing by 0
    return J @ cov @ _T(J) + np.eye(2) * 1e-24


def hybrid_rows(
    val: np.ndarray, R: np.ndarray, X0: np.ndarray, cov: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hybrid (seed 000 eqs. 25–27): the rows C = Rᵀ (…, 3, 3), q = Rᵀ X0 + t(d̂, θ̂, φ̂) (…, 3) of
    C X = q, and their covariance J35 Σ J35ᵀ (…, 3, 3) with J35 of eq. 35."""
    C = _T(R)
    t = line_of_sight(val[..., 1], val[..., 2]) * val[..., :1]
    Jh = hybrid_jacobian(val)
    return C, (C @ X0[..., None])[..., 0] + t, Jh @ cov @ _T(Jh)


def tilt_of(R: np.ndarray) -> np.ndarray:
    """(roll, pitch) (…, 2) an inclinometer with local-to-global rotation R reads at rest: the
    specific force (up, e_z) in local axes u = Rᵀ e_z gives roll = atan2(u_y, u_z),
    pitch = atan2(−u_x, √(u_y² + u_z²)) (the MM7 and CiA 410 convention, docs/protocols/can-tilt.md)."""
    u = _T(R)[..., :, 2]
    return np.stack([np.arctan2(u[..., 1], u[..., 2]), np.arctan2(-u[..., 0], np.hypot(u[..., 1], u[..., 2]))], -1)


def tilt_rows(val: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tilt: residual r = (roll, pitch)̂ − tilt_of(R) (…, 2) and its Jacobian (…, 2, 3) with respect
    to a small rotation δ of the sensor in its own axes, R → R·exp([δ]×) (the unknown is the pose,
    not a point: the calibration's row). The covariance is the observation's own."""
    h = tilt_of(R)
    u = _T(R)[..., :, 2]
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
    # u' = exp(−[δ]×) u ≈ u − δ × u = u + [u]× δ: du/dδ = [u]×
    du = np.zeros((*u.shape[:-1], 3, 3))
    du[..., 0, 1], du[..., 0, 2] = -uz, uy
    du[..., 1, 0], du[..., 1, 2] = uz, -ux
    du[..., 2, 0], du[..., 2, 1] = -uy, ux
    s2 = uy * uy + uz * uz
    n = np.sqrt(s2)
    d_roll = np.stack([np.zeros_like(uy), uz / s2, -uy / s2], -1)
    d_pitch = np.stack([-n, ux * uy / n, ux * uz / n], -1) / (s2 + ux * ux)[..., None]
    dh = np.stack([d_roll, d_pitch], -2) @ du
    return val - h, -dh


def observation_rows(
    kind: str, val: np.ndarray, cov: np.ndarray, X0: np.ndarray, R: np.ndarray, X: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observations of one kind of points, linearised at X: residuals r (…, m), Jacobians
    C = ∂ĥ/∂X (…, m, 3) of the predicted rows and their covariance (…, m, m), so r ≈ C δX + noise.
    The same row functions as the batched `System` (distance_rows, angle_rows, hybrid_rows); for
    the tracker (one observation) and the calibration (all of a kind at once). `val` (…, m) in the
    kind's component order (DESIGN.md §5); any leading dimensions, shared by every argument."""
    if kind == "distance":
        r, u = distance_rows(val[..., 0], X0, X)
        return r[..., None], u[..., None, :], cov[..., :1, :1]
    if kind == "angles":
        C, q = angle_rows(val[..., 0], val[..., 1], R, X0)
        return q - (C @ X[..., None])[..., 0], C, angle_row_cov(val[..., 0], val[..., 1], R, X0, cov, X)
    if kind == "hybrid":
        C, q, S = hybrid_rows(val, R, X0, cov)
        return q - (C @ X[..., None])[..., 0], C, S
    raise ValueError(f"kind {kind!r} has no rows in a point (tilt observes a pose: tilt_rows)")


def _inv_sym(M: np.ndarray) -> np.ndarray:
    """Inverse of a batch of small SPD matrices; masked (identity) padding stays harmless."""
    return np.linalg.inv(M)


def _inv2(M: np.ndarray) -> np.ndarray:
    """Closed-form inverse of a batch of 2×2 matrices (much faster than a batched LAPACK call)."""
    a, b, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
    det = a * d - b * c
    out = np.empty_like(M)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = d / det, -b / det, -c / det, a / det
    return out


class System:
    """Residuals, Jacobians and weights of a batch at a given X (the constant parts precomputed)."""

    def __init__(self, b: ObsBatch) -> None:
        self.b = b
        self.dw = np.where(b.d_mask, 1.0 / np.where(b.d_mask, b.d_var, 1.0), 0.0)
        self.aC, self.aq = angle_rows(b.a_val[..., 0], b.a_val[..., 1], b.a_R, b.a_pos)  # (B,Na,2,3), (B,Na,2)
        self.hC, self.hq, Sh = hybrid_rows(b.h_val, b.h_R, b.h_pos, b.h_cov)
        Sh[~b.h_mask] = np.eye(3)
        self.hW = _inv_sym(Sh) * b.h_mask[..., None, None]

    def angle_weights(self, x: np.ndarray) -> np.ndarray:
        """Ω of the angular rows by the MLPU at X (seed 000 eqs. 30–32 for the n1/n2 form)."""
        b = self.b
        S = angle_row_cov(b.a_val[..., 0], b.a_val[..., 1], b.a_R, b.a_pos, b.a_cov, x[:, None, :])
        S[~b.a_mask] = np.eye(2)
        return _inv2(S) * b.a_mask[..., None, None]

    def cost(self, x: np.ndarray, aW: np.ndarray) -> np.ndarray:
        """Σ rᵀΩr at `x` with the given angular weights (for judging a trial step)."""
        b = self.b
        rd = np.where(b.d_mask, b.d_val - np.linalg.norm(x[:, None, :] - b.d_pos, axis=-1), 0.0)
        ra = self.aq - (self.aC @ x[:, None, :, None])[..., 0]
        rh = (self.hq - (self.hC @ x[:, None, :, None])[..., 0]) * b.h_mask[..., None]
        return (
            (self.dw * rd * rd).sum(1)
            + np.einsum("bni,bnij,bnj->b", ra, aW, ra)
            + np.einsum("bni,bnij,bnj->b", rh, self.hW, rh)
        )

    def normal(self, x: np.ndarray, aW: np.ndarray | None = None):
        """H = Σ JᵀΩJ, g = Σ JᵀΩr, cost = Σ rᵀΩr and the per-row costs; the angular Ω is taken
        at `x` unless given (so a trial step is judged with the weights of the current iterate)."""
        b = self.b
        B = x.shape[0]
        diff = x[:, None, :] - b.d_pos
        g = np.linalg.norm(diff, axis=-1)
        u = diff / np.where(g > 0, g, 1.0)[..., None]
        rd = np.where(b.d_mask, b.d_val - g, 0.0)
        uw = u * self.dw[..., None]
        H = np.swapaxes(uw, 1, 2) @ u
        gv = np.einsum("bni,bn->bi", uw, rd)
        cost_d = self.dw * rd * rd

        if aW is None:
            aW = self.angle_weights(x)
        ra = self.aq - (self.aC @ x[:, None, :, None])[..., 0]  # q − C X
        WC = aW @ self.aC  # (B,Na,2,3)
        C2 = self.aC.reshape(B, -1, 3)
        H += np.swapaxes(C2, 1, 2) @ WC.reshape(B, -1, 3)
        Wr = (aW @ ra[..., None])[..., 0]
        gv += (np.swapaxes(C2, 1, 2) @ Wr.reshape(B, -1, 1))[..., 0]
        cost_a = np.sum(ra * Wr, axis=-1)

        rh = (self.hq - (self.hC @ x[:, None, :, None])[..., 0]) * b.h_mask[..., None]
        WCh = self.hW @ self.hC
        C3 = self.hC.reshape(B, -1, 3)
        H += np.swapaxes(C3, 1, 2) @ WCh.reshape(B, -1, 3)
        Wrh = (self.hW @ rh[..., None])[..., 0]
        gv += (np.swapaxes(C3, 1, 2) @ Wrh.reshape(B, -1, 1))[..., 0]
        cost_h = np.sum(rh * Wrh, axis=-1)
        cost = cost_d.sum(1) + cost_a.sum(1) + cost_h.sum(1)
        return H, gv, cost, (cost_d, cost_a, cost_h)
