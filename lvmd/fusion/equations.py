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
    n1 = np.stack([st, -ct, np.zeros_like(st)], axis=-1)
    n2 = np.stack([ct * sp, st * sp, -cp], axis=-1)
    return np.stack([n1, n2], axis=-2)


def line_of_sight(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Unit local direction of (θ, φ) (DESIGN.md §4)."""
    cp = np.cos(phi)
    return np.stack([cp * np.cos(theta), cp * np.sin(theta), np.sin(phi)], axis=-1)


def hybrid_jacobian(val: np.ndarray) -> np.ndarray:
    """∂t/∂(d, θ, φ) of seed 000 eq. 35 (…, 3, 3)."""
    d, th, ph = val[..., 0], val[..., 1], val[..., 2]
    ct, st, cp, sp = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    J = np.zeros((*val.shape[:-1], 3, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 0, 2] = cp * ct, -d * cp * st, -d * sp * ct
    J[..., 1, 0], J[..., 1, 1], J[..., 1, 2] = cp * st, d * cp * ct, -d * sp * st
    J[..., 2, 0], J[..., 2, 1], J[..., 2, 2] = sp, 0.0, d * cp
    return J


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
        self.an = angle_normals(b.a_val[..., 0], b.a_val[..., 1])  # (B,Na,2,3) local
        self.aC = np.einsum("bnij,bnkj->bnik", self.an, b.a_R)  # rows (R n)ᵀ: (B,Na,2,3)
        self.aq = np.einsum("bnij,bnj->bni", self.aC, b.a_pos)  # C·X0
        Jh = hybrid_jacobian(b.h_val)
        Sh = Jh @ b.h_cov @ np.swapaxes(Jh, -1, -2)
        Sh[~b.h_mask] = np.eye(3)
        self.hW = _inv_sym(Sh) * b.h_mask[..., None, None]
        self.hC = np.swapaxes(b.h_R, -1, -2)  # Rᵀ
        t = line_of_sight(b.h_val[..., 1], b.h_val[..., 2]) * b.h_val[..., :1]
        self.hq = np.einsum("bnij,bnj->bni", self.hC, b.h_pos) + t

    def angle_weights(self, x: np.ndarray) -> np.ndarray:
        """Ω of the angular rows by the MLPU at X (seed 000 eqs. 30–32 for the n1/n2 form)."""
        b = self.b
        loc = np.einsum("bnji,bnj->bni", b.a_R, x[:, None, :] - b.a_pos)  # Rᵀ(X − X0)
        th, ph = b.a_val[..., 0], b.a_val[..., 1]
        st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
        lx, ly, lz = loc[..., 0], loc[..., 1], loc[..., 2]
        J = np.zeros((*th.shape, 2, 2))
        J[..., 0, 0] = ct * lx + st * ly
        J[..., 1, 0] = -st * sp * lx + ct * sp * ly
        J[..., 1, 1] = ct * cp * lx + st * cp * ly + sp * lz
        S = J @ b.a_cov @ np.swapaxes(J, -1, -2)
        S += np.eye(2) * 1e-24  # (1e-12 m)²: keeps a point at a sensor's origin from dividing by 0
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
