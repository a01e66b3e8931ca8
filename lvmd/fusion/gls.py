"""Cooperative fusion of distance, angular and hybrid sensors by GLS (seed 000 §4.2), batched.

The rows and weights of every observation kind are `lvmd.fusion.equations`; this module starts,
iterates and judges them. GLS (eq. 36) is iterated as Gauss–Newton with Levenberg–Marquardt
damping (`lvmd.fusion.lm`), Ω re-evaluated at each iterate, until the step is below `tol_m` (1 nm)
or `max_iter`; the solution is the candidate minimum the data prefer (`lvmd.fusion.candidates`);
the covariance is (Cᵀ Ω C)⁻¹ at the solution, χ² = Σ rᵀ Ω r, dof = (number of scalar equations) − 3.

Batches hold B epochs with up to Nd distance, Na angular and Nh hybrid rows each (masked padding),
so the live loop, `lvmd fuse` and Monte Carlo tools share this one vectorised implementation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvmd.fusion import candidates as cand
from lvmd.fusion import multilateration as ml
from lvmd.fusion.equations import ObsBatch, System, angle_normals, hybrid_jacobian, line_of_sight
from lvmd.fusion.lm import levenberg_marquardt

__all__ = [
    "ObsBatch",
    "Solution",
    "angle_normals",
    "combine_competitive",
    "competitive",
    "hybrid_jacobian",
    "initial_guess",
    "line_of_sight",
    "solve",
]

STATUS_OK = "ok"
STATUS_UNOBSERVABLE = "unobservable"
STATUS_DEGENERATE = "degenerate"
STATUS_NOT_CONVERGED = "not_converged"
STATUS_BEHIND = "behind_sensor"  # the only solution is behind an angular sensor
STATUS_AMBIGUOUS = "ambiguous"  # two solutions fit the observations equally well
MAX_CONDITION = 1e12


@dataclass
class Solution:
    x: np.ndarray  # (B, 3)
    cov: np.ndarray  # (B, 3, 3)
    chi2: np.ndarray  # (B,)
    dof: np.ndarray  # (B,)
    iterations: np.ndarray
    status: np.ndarray  # (B,) object
    d_res: np.ndarray  # (B, Nd) normalised residuals r/σ
    a_res: np.ndarray  # (B, Na) per-row √(rᵀΩr)
    h_res: np.ndarray  # (B, Nh)

    @property
    def ok(self) -> np.ndarray:
        return self.status == STATUS_OK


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
        pts = b.h_pos[sel] + np.einsum(
            "bnij,bnj->bni", b.h_R[sel], line_of_sight(b.h_val[sel, :, 1], b.h_val[sel, :, 2]) * b.h_val[sel, :, :1]
        )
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
            _, _, cost, _ = System(one).normal(cands)
            if abs(cost[0] - cost[1]) <= 1e-6 * max(1.0, cost.max()) + 1.0:
                ambiguous[i] = True
            cands = cands[np.argsort(cost)]
        x[i] = cands[0]
        have[i] = True
    return x, have, ambiguous


def _one_ray(b: ObsBatch) -> np.ndarray:
    """(B,) epochs whose only observations are angles from one place: any number of samples of
    one angular sensor fix a ray, not a point (issue 31: a calibration's start, which calls this
    solver without the fusion's admission, got such photodiodes 'ok' at the sensor's origin)."""
    if b.a_mask.shape[1] == 0:
        return np.zeros(b.B, bool)
    m = b.a_mask[..., None]
    hi = np.where(m, b.a_pos, -np.inf).max(axis=1)
    lo = np.where(m, b.a_pos, np.inf).min(axis=1)
    any_angle = np.asarray(b.a_mask.any(axis=1), bool)
    spread = np.where(any_angle[:, None], hi - lo, 0.0)
    return (np.abs(spread).max(axis=1) < 1e-9) & any_angle & ~b.d_mask.any(1) & ~b.h_mask.any(1)


def solve(
    b: ObsBatch, x0: np.ndarray | None = None, max_iter: int = 50, tol_m: float = 1e-9, multistart: bool = True
) -> Solution:
    """Cooperative GLS of every epoch in `b` (seed 000 eq. 36, iterated); see the module docstring.

    The solution is the candidate minimum with the lowest χ² (`candidates.choose`). Candidates: the start of
    `initial_guess` (or `x0`); for distance-only epochs on (near-)planar networks, also the other
    side of the sensors' plane (book_ch1-3 §4.2.3); and, where the best χ² still fails the energy
    test by orders of magnitude (`MULTISTART_FACTOR`), a deterministic multi-start (`multistart=False`:
    not, for callers whose χ² is large because the sensor poses are rough, e.g. a calibration's start)."""
    B = b.B
    sysm = System(b)
    n_eq = b.n_equations()
    status = np.full(B, STATUS_OK, dtype=object)
    frame = ml.network_frame(_distance_batch(b, slice(None))) if b.d_mask.shape[1] >= 3 else None
    if x0 is None:
        x, have, ambiguous = initial_guess(b, frame)
    else:
        x, have, ambiguous = np.array(x0, float), np.ones(B, bool), np.zeros(B, bool)
    status[~have] = STATUS_UNOBSERVABLE
    status[n_eq < 3] = STATUS_UNOBSERVABLE
    status[_one_ray(b)] = STATUS_UNOBSERVABLE
    active = have & (n_eq >= 3) & (status == STATUS_OK)
    x, iters, conv = levenberg_marquardt(sysm, x, active, max_iter, tol_m)
    cands = cand.Candidates(x, sysm.cost(x, sysm.angle_weights(x)), conv, iters)
    cand.mirror_candidates(b, cands, active, frame, max_iter, tol_m)
    if multistart:
        cand.multistart_candidates(b, cands, active & (n_eq > 3), max_iter, tol_m)
    x, conv, iters, tie = cand.choose(b, cands)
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
    return Solution(
        x=x,
        cov=cov,
        chi2=cost,
        dof=n_eq - 3,
        iterations=iters,
        status=status,
        d_res=np.sqrt(cd) * np.sign(np.where(b.d_mask, b.d_val - np.linalg.norm(x[:, None] - b.d_pos, axis=-1), 0)),
        a_res=np.sqrt(np.maximum(ca, 0)),
        h_res=np.sqrt(np.maximum(ch, 0)),
    )


#: Networks whose out-of-plane spread is below this fraction of their largest spread are solved
#: from both sides of their plane (book_ch1-3 §4.2.3: the mirror point fits nearly as well).


def combine_competitive(x: np.ndarray, cov: np.ndarray, ok: np.ndarray):
    """Competitive fusion, seed 000 eqs. 9–11: X = (Aᵀ W A)⁻¹ Aᵀ W b with A = [I … I]ᵀ and
    W = blockdiag(Σ_i⁻¹), over the systems that localised alone (`ok`, shape (B, S)).

    Returns x (B, 3), cov (B, 3, 3), χ² (B,) of the positions about x, and the number of systems
    used; epochs where no system localised get NaN."""
    _B, _S = ok.shape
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
