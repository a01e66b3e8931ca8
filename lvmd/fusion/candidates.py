"""Which minimum an epoch's solution is (issue 16 §1): candidate minima from other starts, and the
choice between them by χ², the side the sensors face deciding only between equal fits.

- `mirror_candidates`: distance-only epochs on near-planar networks, solved again from the mirror
  image of the first solution through the sensors' plane (book_ch1-3 §4.2.3);
- `multistart_candidates`: epochs whose χ² still fails the energy test by `MULTISTART_FACTOR`,
  solved from a deterministic set of starts around the sensors;
- `choose`: the lowest χ²; among minima within `EQUAL_FIT_DCHI2` of it, the one most sensors face;
  if that still leaves two distinct ones, the epoch is ambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvmd.distributions import chi2_isf
from lvmd.fusion.equations import ObsBatch, System, line_of_sight
from lvmd.fusion.lm import levenberg_marquardt

NEAR_PLANAR_RATIO = 0.2
#: Below this planarity ratio the sensors lie in one plane to rounding: the mirror is exact.
EXACT_PLANE_RATIO = 1e-9
#: Two minima "fit equally well" when their χ² differ by less than χ²₁(0.95): the likelihood-ratio
#: test of one binary choice (which side) cannot tell them apart. Only then does a preference for
#: the side the sensors face decide (`choose`).
EQUAL_FIT_DCHI2 = float(chi2_isf(0.05, 1))
#: A converged χ² above this many times its χ²_dof(0.95) quantile triggers the multi-start: a fit
#: that bad is a wrong basin or gross outliers, and only trying other starts tells which.
MULTISTART_FACTOR = 100.0
#: Candidates closer than this are one solution.
SAME_POINT_M = 1e-5


@dataclass
class Candidates:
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
    sub = System(b.take(np.repeat(idx, K)))
    x = starts.reshape(n * K, 3)
    x, it, conv = levenberg_marquardt(sub, x, np.ones(n * K, bool), max_iter, tol_m)
    cost = sub.cost(x, sub.angle_weights(x))
    return x.reshape(n, K, 3), cost.reshape(n, K), conv.reshape(n, K), it.reshape(n, K)


def _distance_only(b: ObsBatch) -> np.ndarray:
    return (b.a_mask.sum(1) == 0) & (b.h_mask.sum(1) == 0) & (b.d_mask.sum(1) >= 3)


def mirror_candidates(
    b: ObsBatch, cands: Candidates, active: np.ndarray, frame: tuple | None, max_iter: int, tol_m: float
) -> None:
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
        sub = System(b.take(j))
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
    ranges = np.concatenate(
        [np.where(b.d_mask[idx], b.d_val[idx], np.nan), np.where(b.h_mask[idx], b.h_val[idx, :, 0], np.nan)], 1
    )
    has = np.isfinite(ranges).any(axis=1)
    r = np.maximum(spread, 1.0)  # no measured range: the network's own size
    if has.any():
        r[has] = np.nanmedian(ranges[has], axis=1)
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    diag = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) / np.sqrt(3.0)
    shells = [np.zeros((1, 3)), 0.5 * axes, np.concatenate([axes, diag])]
    dirs = np.concatenate(shells)  # (21, 3)
    out = [centroid[:, None, :] + r[:, None, None] * dirs[None]]
    if b.d_val.shape[1]:
        along = b.d_pos[idx] + b.d_val[idx][..., None] * b.d_front[idx]
        along = np.where(b.d_mask[idx][..., None], along, centroid[:, None, :])
        out.append(along)
    return np.concatenate(out, axis=1)


def multistart_candidates(b: ObsBatch, cands: Candidates, active: np.ndarray, max_iter: int, tol_m: float) -> None:
    """Epochs whose best χ² fails the energy test by `MULTISTART_FACTOR`: LM from `_starts`."""
    dof = np.maximum(b.n_equations() - 3, 1)
    best = cands.cost.min(axis=1)
    idx = np.nonzero(active & (best > MULTISTART_FACTOR * chi2_isf(0.05, dof)))[0]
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


def choose(b: ObsBatch, cands: Candidates) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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
