"""Cooperative fusion of distance, angular and hybrid sensors by GLS (seed 000 §4.2), batched.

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
GLS (eq. 36) is iterated as Gauss–Newton with Levenberg–Marquardt damping, Ω re-evaluated at each
iterate, until the step is below `tol_m` (1 nm) or `max_iter`; the covariance is (Cᵀ Ω C)⁻¹ at the
solution, χ² = Σ rᵀ Ω r, dof = (number of scalar equations) − 3.

Batches hold B epochs with up to Nd distance, Na angular and Nh hybrid rows each (masked padding),
so the live loop, `lvmd fuse` and Monte Carlo tools share this one vectorised implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2 as chi2_dist

from lvmd.fusion import multilateration as ml

STATUS_OK = "ok"
STATUS_UNOBSERVABLE = "unobservable"
STATUS_DEGENERATE = "degenerate"
STATUS_NOT_CONVERGED = "not_converged"
STATUS_BEHIND = "behind_sensor"      # the only solution is behind an angular sensor
STATUS_AMBIGUOUS = "ambiguous"       # two solutions fit the observations equally well
MAX_CONDITION = 1e12


def _empty(B: int, n: int, *tail: int) -> np.ndarray:
    return np.zeros((B, n, *tail))


@dataclass
class ObsBatch:
    """B epochs of observations in the global frame's sensor geometry (all SI)."""

    # distance rows
    d_pos: np.ndarray     # (B, Nd, 3)
    d_val: np.ndarray     # (B, Nd)
    d_var: np.ndarray     # (B, Nd)
    d_mask: np.ndarray    # (B, Nd) bool
    d_front: np.ndarray   # (B, Nd, 3) boresights, for the mirror choice of planar networks
    # angular rows
    a_pos: np.ndarray     # (B, Na, 3)
    a_R: np.ndarray       # (B, Na, 3, 3)
    a_val: np.ndarray     # (B, Na, 2) θ, φ
    a_cov: np.ndarray     # (B, Na, 2, 2)
    a_mask: np.ndarray
    # hybrid rows
    h_pos: np.ndarray     # (B, Nh, 3)
    h_R: np.ndarray       # (B, Nh, 3, 3)
    h_val: np.ndarray     # (B, Nh, 3) d, θ, φ
    h_cov: np.ndarray     # (B, Nh, 3, 3)
    h_mask: np.ndarray

    @property
    def B(self) -> int:
        return self.d_val.shape[0]

    @classmethod
    def allocate(cls, B: int, Nd: int, Na: int, Nh: int) -> "ObsBatch":
        eye = np.broadcast_to(np.eye(3), (B, max(Na, 0), 3, 3)).copy()
        eyeh = np.broadcast_to(np.eye(3), (B, max(Nh, 0), 3, 3)).copy()
        return cls(
            d_pos=_empty(B, Nd, 3), d_val=np.ones((B, Nd)), d_var=np.ones((B, Nd)),
            d_mask=np.zeros((B, Nd), bool), d_front=_empty(B, Nd, 3),
            a_pos=_empty(B, Na, 3), a_R=eye, a_val=_empty(B, Na, 2),
            a_cov=np.broadcast_to(np.eye(2), (B, Na, 2, 2)).copy(), a_mask=np.zeros((B, Na), bool),
            h_pos=_empty(B, Nh, 3), h_R=eyeh, h_val=np.concatenate([np.ones((B, Nh, 1)), _empty(B, Nh, 2)], axis=2),
            h_cov=np.broadcast_to(np.eye(3), (B, Nh, 3, 3)).copy(), h_mask=np.zeros((B, Nh), bool))

    def n_equations(self) -> np.ndarray:
        return self.d_mask.sum(1) + 2 * self.a_mask.sum(1) + 3 * self.h_mask.sum(1)

    def take(self, idx: np.ndarray) -> "ObsBatch":
        return ObsBatch(**{k: getattr(self, k)[idx] for k in self.__dataclass_fields__})

    def restricted(self, d=None, a=None, h=None) -> "ObsBatch":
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


@dataclass
class Solution:
    x: np.ndarray          # (B, 3)
    cov: np.ndarray        # (B, 3, 3)
    chi2: np.ndarray       # (B,)
    dof: np.ndarray        # (B,)
    iterations: np.ndarray
    status: np.ndarray     # (B,) object
    d_res: np.ndarray      # (B, Nd) normalised residuals r/σ
    a_res: np.ndarray      # (B, Na) per-row √(rᵀΩr)
    h_res: np.ndarray      # (B, Nh)

    @property
    def ok(self) -> np.ndarray:
        return self.status == STATUS_OK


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
    J = np.zeros(val.shape[:-1] + (3, 3))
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


class _System:
    """Residuals, Jacobians and weights of a batch at a given X (the constant parts precomputed)."""

    def __init__(self, b: ObsBatch) -> None:
        self.b = b
        self.dw = np.where(b.d_mask, 1.0 / np.where(b.d_mask, b.d_var, 1.0), 0.0)
        self.an = angle_normals(b.a_val[..., 0], b.a_val[..., 1])                # (B,Na,2,3) local
        self.aC = np.einsum("bnij,bnkj->bnik", self.an, b.a_R)                     # rows (R n)ᵀ: (B,Na,2,3)
        self.aq = np.einsum("bnij,bnj->bni", self.aC, b.a_pos)                     # C·X0
        Jh = hybrid_jacobian(b.h_val)
        Sh = Jh @ b.h_cov @ np.swapaxes(Jh, -1, -2)
        Sh[~b.h_mask] = np.eye(3)
        self.hW = _inv_sym(Sh) * b.h_mask[..., None, None]
        self.hC = np.swapaxes(b.h_R, -1, -2)                                       # Rᵀ
        t = line_of_sight(b.h_val[..., 1], b.h_val[..., 2]) * b.h_val[..., :1]
        self.hq = np.einsum("bnij,bnj->bni", self.hC, b.h_pos) + t

    def angle_weights(self, x: np.ndarray) -> np.ndarray:
        """Ω of the angular rows by the MLPU at X (seed 000 eqs. 30–32 for the n1/n2 form)."""
        b = self.b
        loc = np.einsum("bnji,bnj->bni", b.a_R, x[:, None, :] - b.a_pos)          # Rᵀ(X − X0)
        th, ph = b.a_val[..., 0], b.a_val[..., 1]
        st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
        lx, ly, lz = loc[..., 0], loc[..., 1], loc[..., 2]
        J = np.zeros(th.shape + (2, 2))
        J[..., 0, 0] = ct * lx + st * ly
        J[..., 1, 0] = -st * sp * lx + ct * sp * ly
        J[..., 1, 1] = ct * cp * lx + st * cp * ly + sp * lz
        S = J @ b.a_cov @ np.swapaxes(J, -1, -2)
        S += np.eye(2) * 1e-24   # (1e-12 m)²: keeps a point at a sensor's origin from dividing by 0
        S[~b.a_mask] = np.eye(2)
        return _inv2(S) * b.a_mask[..., None, None]

    def cost(self, x: np.ndarray, aW: np.ndarray) -> np.ndarray:
        """Σ rᵀΩr at `x` with the given angular weights (for judging a trial step)."""
        b = self.b
        rd = np.where(b.d_mask, b.d_val - np.linalg.norm(x[:, None, :] - b.d_pos, axis=-1), 0.0)
        ra = self.aq - (self.aC @ x[:, None, :, None])[..., 0]
        rh = (self.hq - (self.hC @ x[:, None, :, None])[..., 0]) * b.h_mask[..., None]
        return ((self.dw * rd * rd).sum(1) + np.einsum("bni,bnij,bnj->b", ra, aW, ra)
                + np.einsum("bni,bnij,bnj->b", rh, self.hW, rh))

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
        ra = self.aq - (self.aC @ x[:, None, :, None])[..., 0]                   # q − C X
        WC = aW @ self.aC                                                          # (B,Na,2,3)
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


def _distance_batch(b: ObsBatch, idx) -> ml.DistanceBatch:
    return ml.DistanceBatch(b.d_pos[idx], b.d_val[idx], np.sqrt(b.d_var[idx]), b.d_mask[idx], b.d_front[idx])


def initial_guess(b: ObsBatch, frame: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Starting points without user input, a flag for epochs that have none, and a flag for
    epochs with two equally good starting points (a ray and a sphere cutting twice in front).

    Priority per epoch: (1) hybrid rows → the weighted mean of their points (eq. 26 solved alone);
    (2) ≥ 2 angular rows → ordinary LS of the line constraints (linear triangulation, seed 001 §2);
    (3) distances only → linearised multilateration (`multilateration.initial_guess`);
    (4) one angular sensor and a distance → the camera ray cut by the distance sphere (the root in
    front of the sensor, nearest the sphere centre's projection).
    `frame` is `multilateration.network_frame` of the batch's distance rows when the caller has it.
    """
    B = b.B
    x = np.zeros((B, 3))
    have = np.zeros(B, bool)
    ambiguous = np.zeros(B, bool)
    nh, na, nd = b.h_mask.sum(1), b.a_mask.sum(1), b.d_mask.sum(1)
    # (1) hybrid
    sel = nh > 0
    if sel.any():
        pts = b.h_pos[sel] + np.einsum("bnij,bnj->bni", b.h_R[sel],
                                       line_of_sight(b.h_val[sel, :, 1], b.h_val[sel, :, 2]) * b.h_val[sel, :, :1])
        w = b.h_mask[sel].astype(float)
        x[sel] = (pts * w[..., None]).sum(1) / w.sum(1)[:, None]
        have[sel] = True
    # (2) angular OLS
    sel = ~have & (na >= 2)
    if sel.any():
        an = angle_normals(b.a_val[sel, :, 0], b.a_val[sel, :, 1])
        C = np.einsum("bnij,bnkj->bnik", an, b.a_R[sel]) * b.a_mask[sel][..., None, None]
        q = np.einsum("bnij,bnj->bni", C, b.a_pos[sel])
        H = np.einsum("bnki,bnkj->bij", C, C)
        g = np.einsum("bnki,bnk->bi", C, q)
        ok = np.linalg.cond(H) < 1e12
        idx = np.nonzero(sel)[0]
        x[idx[ok]] = np.linalg.solve(H[ok], g[ok][..., None])[..., 0]
        have[idx[ok]] = True
    # (3) distances only
    sel = ~have & (na == 0) & (nd >= 4)
    if sel.any():
        x[sel] = ml.initial_guess(_distance_batch(b, sel), None if frame is None else tuple(f[sel] for f in frame))
        have[sel] = True
    # (4) one ray and a sphere
    sel = ~have & (na >= 1) & (nd >= 1)
    for i in np.nonzero(sel)[0]:  # rare configurations; a short loop over those epochs only
        k = int(np.argmax(b.a_mask[i]))
        j = int(np.argmax(b.d_mask[i]))
        u = b.a_R[i, k] @ line_of_sight(b.a_val[i, k, 0], b.a_val[i, k, 1])
        o = b.a_pos[i, k] - b.d_pos[i, j]
        # |o + s u|² = d²  →  s² + 2 (o·u) s + |o|² − d² = 0; only roots in front of the sensor
        ou, disc = o @ u, (o @ u) ** 2 - (o @ o - b.d_val[i, j] ** 2)
        roots = [s for s in (-ou + np.sqrt(max(disc, 0.0)), -ou - np.sqrt(max(disc, 0.0))) if s > 0]
        if not roots:
            continue
        cands = np.array([b.a_pos[i, k] + s * u for s in roots])
        if len(cands) == 2:  # keep the candidate the other observations prefer
            one = b.take(np.array([i, i]))
            _, _, cost, _ = _System(one).normal(cands)
            if abs(cost[0] - cost[1]) <= 1e-6 * max(1.0, cost.max()) + 1.0:
                ambiguous[i] = True
            cands = cands[np.argsort(cost)]
        x[i] = cands[0]
        have[i] = True
    return x, have, ambiguous




def solve(b: ObsBatch, x0: np.ndarray | None = None, max_iter: int = 50, tol_m: float = 1e-9) -> Solution:
    """Cooperative GLS of every epoch in `b` (seed 000 eq. 36, iterated); see the module docstring.

    The solution is the candidate minimum with the lowest χ² (`_choose`). Candidates: the start of
    `initial_guess` (or `x0`); for distance-only epochs on (near-)planar networks, also the other
    side of the sensors' plane (book_ch1-3 §4.2.3); and, where the best χ² still fails the energy
    test by orders of magnitude (`MULTISTART_FACTOR`), a deterministic multi-start."""
    B = b.B
    sysm = _System(b)
    n_eq = b.n_equations()
    status = np.full(B, STATUS_OK, dtype=object)
    frame = ml.network_frame(_distance_batch(b, slice(None))) if b.d_mask.shape[1] >= 3 else None
    if x0 is None:
        x, have, ambiguous = initial_guess(b, frame)
    else:
        x, have, ambiguous = np.array(x0, float), np.ones(B, bool), np.zeros(B, bool)
    status[~have] = STATUS_UNOBSERVABLE
    status[n_eq < 3] = STATUS_UNOBSERVABLE
    active = have & (n_eq >= 3)
    x, iters, conv = _lm(sysm, x, active, max_iter, tol_m)
    cands = _Candidates(x, sysm.cost(x, sysm.angle_weights(x)), conv, iters)
    _mirror_candidates(b, cands, active, frame, max_iter, tol_m)
    _multistart_candidates(b, cands, active & (n_eq > 3), max_iter, tol_m)
    x, conv, iters, tie = _choose(b, cands)
    ambiguous |= tie

    H, _, cost, (cd, ca, ch) = sysm.normal(x)
    ev = np.linalg.eigvalsh(H)
    bad = ~np.all(np.isfinite(ev), axis=1) | (ev[:, 0] <= ev[:, 2] / MAX_CONDITION)
    status[(status == STATUS_OK) & bad] = STATUS_DEGENERATE
    status[(status == STATUS_OK) & ~conv] = STATUS_NOT_CONVERGED
    status[(status == STATUS_OK) & ambiguous & ((n_eq == 3) | tie)] = STATUS_AMBIGUOUS
    # a triangulated point must lie in front of the angular sensors (the line constraint is two-sided)
    if b.a_mask.any():
        loc = np.einsum("bnji,bnj->bni", b.a_R, x[:, None, :] - b.a_pos)
        dirs = line_of_sight(b.a_val[..., 0], b.a_val[..., 1])
        behind = ((np.sum(loc * dirs, -1) < 0) & b.a_mask).any(1)
        status[(status == STATUS_OK) & behind] = STATUS_BEHIND
    cov = np.full((B, 3, 3), np.nan)
    good = ~bad
    cov[good] = np.linalg.inv(H[good])
    return Solution(x=x, cov=cov, chi2=cost, dof=n_eq - 3, iterations=iters, status=status,
                    d_res=np.sqrt(cd) * np.sign(np.where(b.d_mask, b.d_val - np.linalg.norm(x[:, None] - b.d_pos, axis=-1), 0)),
                    a_res=np.sqrt(np.maximum(ca, 0)), h_res=np.sqrt(np.maximum(ch, 0)))


#: Networks whose out-of-plane spread is below this fraction of their largest spread are solved
#: from both sides of their plane (book_ch1-3 §4.2.3: the mirror point fits nearly as well).
NEAR_PLANAR_RATIO = 0.2
#: Below this planarity ratio the sensors lie in one plane to rounding: the mirror is exact.
EXACT_PLANE_RATIO = 1e-9
#: Two minima "fit equally well" when their χ² differ by less than χ²₁(0.95): the likelihood-ratio
#: test of one binary choice (which side) cannot tell them apart. Only then does a preference for
#: the side the sensors face decide (`_choose`).
EQUAL_FIT_DCHI2 = float(chi2_dist.isf(0.05, 1))
#: A converged χ² above this many times its χ²_dof(0.95) quantile triggers the multi-start: a fit
#: that bad is a wrong basin or gross outliers, and only trying other starts tells which.
MULTISTART_FACTOR = 100.0
#: Candidates closer than this are one solution.
SAME_POINT_M = 1e-5


@dataclass
class _Candidates:
    """Converged minima per epoch: x (B, C, 3), χ² (B, C) (inf where not tried), converged and
    LM iterations (B, C) of the run that reached each."""

    x: np.ndarray
    cost: np.ndarray
    conv: np.ndarray
    iters: np.ndarray

    def __post_init__(self) -> None:
        self.x, self.cost = self.x[:, None, :], self.cost[:, None]
        self.conv, self.iters = self.conv[:, None], self.iters[:, None]

    def add(self, idx: np.ndarray, x: np.ndarray, cost: np.ndarray, conv: np.ndarray, iters: np.ndarray) -> None:
        """Candidates for epochs `idx`, one or several per epoch (x (n, K, 3), the rest (n, K))."""
        B, K = self.x.shape[0], x.shape[1]
        xs, cs = np.zeros((B, K, 3)), np.full((B, K), np.inf)
        vs, its = np.zeros((B, K), bool), np.zeros((B, K), int)
        xs[idx], cs[idx], vs[idx], its[idx] = x, np.where(np.isfinite(cost), cost, np.inf), conv, iters
        self.x = np.concatenate([self.x, xs], axis=1)
        self.cost = np.concatenate([self.cost, cs], axis=1)
        self.conv = np.concatenate([self.conv, vs], axis=1)
        self.iters = np.concatenate([self.iters, its], axis=1)


def _solve_from(b: ObsBatch, idx: np.ndarray, starts: np.ndarray, max_iter: int, tol_m: float):
    """LM from K starts (n, K, 3) for each of the epochs `idx`, as one batch of n·K problems."""
    n, K = starts.shape[:2]
    sub = _System(b.take(np.repeat(idx, K)))
    x = starts.reshape(n * K, 3)
    x, it, conv = _lm(sub, x, np.ones(n * K, bool), max_iter, tol_m)
    cost = sub.cost(x, sub.angle_weights(x))
    return x.reshape(n, K, 3), cost.reshape(n, K), conv.reshape(n, K), it.reshape(n, K)


def _distance_only(b: ObsBatch) -> np.ndarray:
    return (b.a_mask.sum(1) == 0) & (b.h_mask.sum(1) == 0) & (b.d_mask.sum(1) >= 3)


def _mirror_candidates(b: ObsBatch, cands: _Candidates, active: np.ndarray, frame: tuple | None, max_iter: int,
                       tol_m: float) -> None:
    """Distance-only epochs on near-planar networks: LM again from the first solution's mirror
    image through the sensors' best-fit plane (the other side of book_ch1-3 §4.2.3)."""
    idx = np.nonzero(active & _distance_only(b))[0]
    if not len(idx) or frame is None:
        return
    centroid, normal, ratio = (f[idx] for f in frame)
    near = ratio < NEAR_PLANAR_RATIO
    if not near.any():
        return
    idx, centroid, normal, ratio = idx[near], centroid[near], normal[near], ratio[near]
    x = cands.x[idx, 0]
    h = np.sum((x - centroid) * normal, axis=1)
    mirror = x - 2.0 * h[:, None] * normal
    # an exactly planar network (a ceiling at one height): the mirror image of a minimum is a
    # minimum with the same χ², by symmetry; only its cost is evaluated, no second LM
    flat = ratio < EXACT_PLANE_RATIO
    if flat.any():
        j = idx[flat]
        sub = _System(b.take(j))
        cost = sub.cost(mirror[flat], sub.angle_weights(mirror[flat]))
        cands.add(j, mirror[flat][:, None], cost[:, None], cands.conv[j, :1], cands.iters[j, :1])
    if (~flat).any():
        cands.add(idx[~flat], *_solve_from(b, idx[~flat], mirror[~flat][:, None, :], max_iter, tol_m))


def _starts(b: ObsBatch, idx: np.ndarray) -> np.ndarray:
    """Deterministic starting points (n, K, 3) around the sensors of epochs `idx`: their centroid,
    a shell of 6 points at half the median range and one of 14 at the median range (axes and
    cube diagonals), and every distance sensor's boresight at its measured range."""
    pos = np.concatenate([b.d_pos[idx], b.a_pos[idx], b.h_pos[idx]], axis=1)
    m = np.concatenate([b.d_mask[idx], b.a_mask[idx], b.h_mask[idx]], axis=1).astype(float)
    centroid = (pos * m[..., None]).sum(1) / np.maximum(m.sum(1), 1.0)[:, None]
    spread = np.sqrt((((pos - centroid[:, None]) ** 2).sum(-1) * m).sum(1) / np.maximum(m.sum(1), 1.0))
    ranges = np.where(b.d_mask[idx], b.d_val[idx], np.nan)
    with np.errstate(all="ignore"):
        r = np.nanmedian(np.concatenate([ranges, np.where(b.h_mask[idx], b.h_val[idx, :, 0], np.nan)], 1), axis=1)
    r = np.where(np.isfinite(r), r, np.maximum(spread, 1.0))
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    diag = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) / np.sqrt(3.0)
    shells = [np.zeros((1, 3)), 0.5 * axes, np.concatenate([axes, diag])]
    dirs = np.concatenate(shells)                                             # (21, 3)
    out = [centroid[:, None, :] + r[:, None, None] * dirs[None]]
    if b.d_val.shape[1]:
        along = b.d_pos[idx] + b.d_val[idx][..., None] * b.d_front[idx]
        along = np.where(b.d_mask[idx][..., None], along, centroid[:, None, :])
        out.append(along)
    return np.concatenate(out, axis=1)


def _multistart_candidates(b: ObsBatch, cands: _Candidates, active: np.ndarray, max_iter: int,
                           tol_m: float) -> None:
    """Epochs whose best χ² fails the energy test by `MULTISTART_FACTOR`: LM from `_starts`."""
    dof = np.maximum(b.n_equations() - 3, 1)
    best = cands.cost.min(axis=1)
    idx = np.nonzero(active & (best > MULTISTART_FACTOR * chi2_dist.isf(0.05, dof)))[0]
    if len(idx):
        cands.add(idx, *_solve_from(b, idx, _starts(b, idx), max_iter, tol_m))


def _in_front_count(b: ObsBatch, x: np.ndarray) -> np.ndarray:
    """(B, C): how many of each epoch's sensors face candidate x (B, C, 3): distance sensors by
    their boresight, angular and hybrid sensors by the measured line of sight."""
    n = np.einsum("bcnk,bnk->bcn", x[:, :, None, :] - b.d_pos[:, None], b.d_front) > 0
    count = (n & b.d_mask[:, None]).sum(-1)
    for pre, th, ph in (("a", 0, 1), ("h", 1, 2)):
        mask = getattr(b, f"{pre}_mask")
        if not mask.shape[1]:
            continue
        R, pos, val = getattr(b, f"{pre}_R"), getattr(b, f"{pre}_pos"), getattr(b, f"{pre}_val")
        dirs = np.einsum("bnij,bnj->bni", R, line_of_sight(val[..., th], val[..., ph]))
        ahead = np.einsum("bcnk,bnk->bcn", x[:, :, None, :] - pos[:, None], dirs) > 0
        count += (ahead & mask[:, None]).sum(-1)
    return count


def _choose(b: ObsBatch, cands: _Candidates) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The candidate the data prefer: the lowest χ², unless other distinct candidates fit equally
    well (Δχ² < `EQUAL_FIT_DCHI2`); among those, the one most sensors face. When that still leaves
    two distinct candidates, the epoch is ambiguous. Returns x (B, 3), converged, iterations and
    ambiguous (B,)."""
    B = cands.x.shape[0]
    rows = np.arange(B)
    best = np.argmin(cands.cost, axis=1)
    if cands.x.shape[1] == 1:
        return cands.x[:, 0], cands.conv[:, 0], cands.iters[:, 0], np.zeros(B, bool)
    equal = cands.cost <= cands.cost[rows, best][:, None] + EQUAL_FIT_DCHI2
    front = np.where(equal, _in_front_count(b, cands.x), -1)
    top = front == front.max(axis=1, keepdims=True)
    # among the most-faced candidates, the lowest χ²
    pick = np.argmin(np.where(top, cands.cost, np.inf), axis=1)
    x = cands.x[rows, pick]
    apart = np.linalg.norm(cands.x - x[:, None, :], axis=-1) > SAME_POINT_M
    tie = (top & apart).any(axis=1)
    return x, cands.conv[rows, pick], cands.iters[rows, pick], tie


def _lm(sysm: _System, x: np.ndarray, active: np.ndarray, max_iter: int, tol_m: float):
    """Vectorised Levenberg–Marquardt over epochs; a step is kept only if it lowers rᵀΩr."""
    B = x.shape[0]
    x = x.copy()
    lam = np.full(B, 1e-6)
    active = active.copy()
    iters = np.zeros(B, int)
    conv = np.zeros(B, bool)
    eye = np.eye(3)
    aW = sysm.angle_weights(x)
    H, g, cost, _ = sysm.normal(x, aW)
    for it in range(max_iter):
        if not active.any():
            break
        if B > 64 and active.sum() < B // 4:   # a few stragglers: finish them on a compact batch
            idx = np.nonzero(active)[0]
            xs, its, cs = _lm(_System(sysm.b.take(idx)), x[idx], np.ones(len(idx), bool), max_iter - it, tol_m)
            x[idx], iters[idx], conv[idx] = xs, iters[idx] + its, cs
            break
        # whole-batch evaluations: cheaper than re-slicing the batch as epochs converge
        diag = np.einsum("bii->bi", H)
        floor = 1e-12 * diag.sum(axis=1, keepdims=True) + 1e-300   # keeps rank-deficient H solvable
        Hd = H + (lam[:, None] * np.maximum(diag, floor))[:, :, None] * eye
        Hd[~active] = eye
        step = np.linalg.solve(Hd, g[..., None])[..., 0]
        step[~active] = 0.0
        x_new = x + step
        cost_new = sysm.cost(x_new, aW)                     # judged with the current weights
        better = active & (cost_new <= cost * (1 + 1e-12) + 1e-300)
        worse = active & ~better
        x[better] = x_new[better]
        lam[better] = np.maximum(lam[better] / 10, 1e-12)
        lam[worse] *= 10
        iters[active] += 1
        # a step below tol_m ends the iteration whether or not rounding let it lower the cost
        small = active & (np.linalg.norm(step, axis=1) < tol_m)
        stuck = worse & (lam > 1e8)
        done = small | stuck
        conv[done] = True
        active &= ~done
        aW = sysm.angle_weights(x)                          # Ω re-evaluated at the new iterate
        H, g, cost, _ = sysm.normal(x, aW)
    return x, iters, conv


def combine_competitive(x: np.ndarray, cov: np.ndarray, ok: np.ndarray):
    """Competitive fusion, seed 000 eqs. 9–11: X = (Aᵀ W A)⁻¹ Aᵀ W b with A = [I … I]ᵀ and
    W = blockdiag(Σ_i⁻¹), over the systems that localised alone (`ok`, shape (B, S)).

    Returns x (B, 3), cov (B, 3, 3), χ² (B,) of the positions about x, and the number of systems
    used; epochs where no system localised get NaN."""
    B, S = ok.shape
    covs = np.where(ok[..., None, None], cov, np.eye(3))
    W = np.linalg.inv(covs) * ok[..., None, None]
    N = W.sum(axis=1)
    used = ok.sum(axis=1)
    N[used == 0] = np.eye(3)
    C = np.linalg.inv(N)
    xs = np.where(ok[..., None], x, 0.0)
    X = np.einsum("bij,bj->bi", C, np.einsum("bsij,bsj->bi", W, xs))
    e = np.where(ok[..., None], x - X[:, None, :], 0.0)
    chi2 = np.einsum("bsi,bsij,bsj->b", e, W, e)
    X[used == 0] = np.nan
    C[used == 0] = np.nan
    return X, C, chi2, used


def competitive(b: ObsBatch, systems: list[dict]):
    """Competitive fusion of a batch (seed 000 §4.1): each system — a dict of row slots
    {"d": [...], "a": [...], "h": [...]} — localises alone, then `combine_competitive`.
    Returns (x, cov, χ², systems used, per-system solutions)."""
    subs = [solve(b.restricted(**s)) for s in systems]
    ok = np.stack([s.ok for s in subs], axis=1)
    x, cov, chi2, used = combine_competitive(np.stack([s.x for s in subs], 1), np.stack([s.cov for s in subs], 1), ok)
    return x, cov, chi2, used, subs
