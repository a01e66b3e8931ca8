"""Correspondence of unlabelled camera blobs by epipolar geometry (book §3.3.3, eqs. 3.15–3.22).

Two views of one marker M from camera centres C1, C2 are coplanar with the base b = C2 − C1:
    a1 · (b × a2) = a1ᵀ T a2 = 0,  T = [b]×                       (book eqs. 3.15–3.16)
With a_i = R_iᵀ K_i⁻¹ [u v 1]ᵀ (eq. 3.17, R_i world→camera) this is [u1 v1 1] F [u2 v2 1]ᵀ = 0 with
F = K1⁻ᵀ R1 T R2ᵀ K2⁻¹ (eq. 3.18); d_e of eq. 3.19 is the algebraic residual. Matching uses the
scale-free form e = a1·(b × a2)/(|a1||b||a2|) on unit rays (the sine of the angle by which the two
rays miss a common plane), so one threshold serves every camera pair.

Matching (book's threshold + minimum-search rules): for every pair of a reference view's blob
and a candidate blob in another view, |e| below `eps` is admissible, and blobs are paired greedily
by increasing |e| (the minimum search, comparing |d_e| as erratum 17 requires), one-to-one. A
matched set is then triangulated with the cooperative GLS and rejected if its χ² fails the energy
test (eq. 3.22's residual check, book ch. 6): a wrong match does not pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvmd.distributions import chi2_ppf
from lvmd.fusion.equations import ObsBatch, System, line_of_sight
from lvmd.fusion.gls import solve


def skew(b: np.ndarray) -> np.ndarray:
    """T = [b]× of book eq. 3.16."""
    return np.array([[0.0, -b[2], b[1]], [b[2], 0.0, -b[0]], [-b[1], b[0], 0.0]])


def fundamental_matrix(K1, R1, C1, K2, R2, C2) -> np.ndarray:
    """F = K1⁻ᵀ R1 T R2ᵀ K2⁻¹ (book eq. 3.18); R_i maps world to camera, K_i is 3×3."""
    T = skew(np.asarray(C2, float) - np.asarray(C1, float))
    return np.linalg.inv(K1).T @ R1 @ T @ R2.T @ np.linalg.inv(K2)


def epipolar_residual(F: np.ndarray, p1, p2) -> float:
    """d_e = [u1 v1 1] F [u2 v2 1]ᵀ (book eq. 3.19), algebraic."""
    return float(np.append(p1, 1.0) @ F @ np.append(p2, 1.0))


@dataclass
class View:
    """One camera's blobs in one frame: the camera pose and each blob's (θ, φ) with covariance."""

    camera: str
    position: np.ndarray  # C, m
    R: np.ndarray  # camera → world (the site's R(ω, φ, κ))
    angles: np.ndarray  # (n_blobs, 2) θ, φ in the camera frame
    cov: np.ndarray  # (n_blobs, 2, 2)

    def rays(self) -> np.ndarray:
        return line_of_sight(self.angles[:, 0], self.angles[:, 1]) @ self.R.T


@dataclass
class Match:
    views: list[tuple[int, int]]  # (view index, blob index)
    x: np.ndarray | None
    cov: np.ndarray | None
    chi2: float
    dof: int
    accepted: bool


def coplanarity(C1, r1, C2, r2) -> np.ndarray:
    """e = r1·(b × r2)/|b| for unit rays (…, 3): the scale-free epipolar residual."""
    b = np.asarray(C2, float) - np.asarray(C1, float)
    return np.einsum("...i,...i->...", r1, np.cross(b, r2)) / np.linalg.norm(b)


def match_blobs(views: list[View], eps: float = 2e-3, alpha: float = 0.01) -> list[Match]:
    """Group blobs of several views into markers and triangulate each group.

    The reference is the view with most blobs and, among those, the one whose blobs are furthest
    apart (two markers nearly on one line of sight make a poor reference, book C5); every other
    view's blobs are assigned to the reference blobs by the threshold + minimum-|e| rule,
    one-to-one."""
    from scipy.optimize import linear_sum_assignment  # here: scipy.optimize costs ≈ 0.3 s to import

    if len(views) < 2:
        return []

    def separation(v: View) -> float:
        r = v.rays()
        if len(r) < 2:
            return np.pi
        c = np.clip(r @ r.T, -1, 1)
        np.fill_diagonal(c, -1)
        return float(np.arccos(c.max()))

    ref = max(range(len(views)), key=lambda i: (len(views[i].angles), separation(views[i])))
    rr = views[ref].rays()
    groups: list[list[tuple[int, int]]] = [[(ref, k)] for k in range(len(rr))]
    for vi, v in enumerate(views):
        if vi == ref or len(v.angles) == 0:
            continue
        r = v.rays()
        e = np.abs(coplanarity(views[ref].position, rr[:, None, :], v.position, r[None, :, :]))
        taken_ref, taken_blob = set(), set()
        for flat in np.argsort(e, axis=None):
            i, j = np.unravel_index(flat, e.shape)
            if e[i, j] > eps:
                break
            if i in taken_ref or j in taken_blob:
                continue
            groups[i].append((vi, int(j)))
            taken_ref.add(i)
            taken_blob.add(j)
    groups = [g for g in groups if len(g) >= 2]
    if not groups:
        return []
    # Refinement: seed each group with its most consistent pair of views (least triangulation
    # χ²), then give every other view's blobs to the seeds by least total normalised miss
    # (Hungarian assignment with a χ²₂(0.999) gate). A wrong blob admitted by the epipolar
    # threshold cannot steer the seed, and a view where two markers nearly coincide is decided
    # by the geometry of the others.
    pairs = [(gi, a, b) for gi, g in enumerate(groups) for a in range(len(g)) for b in range(a + 1, len(g))]
    psol = _triangulate(views, [[groups[gi][a], groups[gi][b]] for gi, a, b in pairs])
    best: dict[int, tuple[float, int]] = {}
    for k, (gi, _, _) in enumerate(pairs):
        c = float(psol.chi2[k]) if psol.ok[k] else np.inf
        if c < best.get(gi, (np.inf, -1))[0]:
            best[gi] = (c, k)
    keep = sorted(best)
    seeds = [[groups[gi][pairs[best[gi][1]][1]], groups[gi][pairs[best[gi][1]][2]]] for gi in keep]
    X = psol.x[[best[gi][1] for gi in keep]]
    XC = psol.cov[[best[gi][1] for gi in keep]]
    gate = chi2_ppf(0.999, 2)
    new_groups = [list(s) for s in seeds]
    for vi, v in enumerate(views):
        if len(v.angles) == 0:
            continue
        rows_free = [i for i, sd in enumerate(seeds) if all(m[0] != vi for m in sd)]
        taken = {m[1] for sd in seeds for m in sd if m[0] == vi}
        cols_free = [j for j in range(len(v.angles)) if j not in taken]
        if not rows_free or not cols_free:
            continue
        cost = _miss(v, X[rows_free], XC[rows_free])[:, cols_free]
        rows, cols = linear_sum_assignment(np.where(cost <= gate, cost, 1e12))
        for i, j in zip(rows, cols, strict=True):
            if cost[i, j] <= gate:
                new_groups[rows_free[i]].append((vi, cols_free[j]))
    groups = new_groups
    sol = _triangulate(views, groups)
    out = []
    for gi, g in enumerate(groups):
        dof = int(sol.dof[gi])
        ok = bool(sol.ok[gi])
        chi2 = float(sol.chi2[gi])
        passed = ok and (dof < 1 or chi2 <= float(chi2_ppf(1 - alpha, dof)))
        out.append(Match(g, sol.x[gi] if ok else None, sol.cov[gi] if ok else None, chi2, dof, passed))
    return out


def _triangulate(views: list[View], groups: list[list[tuple[int, int]]]):
    n_max = max(len(g) for g in groups)
    b = ObsBatch.allocate(len(groups), 0, n_max, 0)
    for gi, g in enumerate(groups):
        for k, (vi, bj) in enumerate(g):
            v = views[vi]
            b.a_pos[gi, k], b.a_R[gi, k] = v.position, v.R
            b.a_val[gi, k], b.a_cov[gi, k], b.a_mask[gi, k] = v.angles[bj], v.cov[bj], True
    return solve(b)


def _miss(v: View, X: np.ndarray, X_cov: np.ndarray) -> np.ndarray:
    """(n_points, n_blobs) χ² of each blob's angular rows at each point, the point's own
    covariance included: r = (n1·x, n2·x), S = Ω⁻¹ + C Σ_X Cᵀ (the fusion rows' metric)."""
    n, nb = len(X), len(v.angles)
    b = ObsBatch.allocate(n * nb, 0, 1, 0)
    b.a_pos[:, 0], b.a_R[:, 0] = v.position, v.R
    b.a_val[:, 0] = np.tile(v.angles, (n, 1))
    b.a_cov[:, 0] = np.tile(v.cov, (n, 1, 1))
    b.a_mask[:] = True
    sysm = System(b)
    x = np.repeat(np.nan_to_num(X), nb, axis=0)
    Sx = np.repeat(np.nan_to_num(X_cov), nb, axis=0)
    C = sysm.aC[:, 0]  # (n·nb, 2, 3)
    r = sysm.aq[:, 0] - np.einsum("bij,bj->bi", C, x)
    S = np.linalg.inv(sysm.angle_weights(x)[:, 0]) + C @ Sx @ np.swapaxes(C, 1, 2)
    cost = np.einsum("bi,bij,bj->b", r, np.linalg.inv(S), r).reshape(n, nb)
    # a point behind the camera is no match
    loc = (x - v.position) @ v.R
    behind = (np.einsum("bi,bi->b", loc, line_of_sight(b.a_val[:, 0, 0], b.a_val[:, 0, 1])) <= 0).reshape(n, nb)
    return np.where(behind, np.inf, cost)
