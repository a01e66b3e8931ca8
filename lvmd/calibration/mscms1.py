"""The three MScMS-I calibration procedures (book §5.5; issue 12 item 3): the positions of
distance-only nodes (Cricket beacons) from an artefact of M embedded devices (the plan's body; its
targets are the devices, e.g. the 700 mm square's corners and centre) placed at P stations.

- `mscms1-anchored`, procedure 1 (§5.5.1): every station's pose is known (the plan's `pose`), so
  the M·P reference points R_j are known; each node is multilaterated on its own against the
  references it has a distance to (eqs. 5.2–5.6), if |I_i| > 3 (eq. 5.3's condition).
- `mscms1-free`, procedure 2 (§5.5.2): in each station's artefact frame every node with ≥ 3
  device distances is localised (eq. 5.5 with the body's coordinates as R_j); the nodes' pairwise
  distances there (eq. 5.7) are averaged over the stations that saw both (eq. 5.8) into the matrix
  of eq. 5.9, and every node position is solved at once from it (eq. 5.11) from an MDS/SMACOF
  start (lvmd.calibration.mds); each node needs distances to ≥ 4 others.
- `mscms1-planar`, procedure 3 (§5.5.3): the artefact is moved on a level plane, its frame's
  z = 0 on the support's (the plan's frame: the support is z = 0); as procedure 2 but with 2-D
  distances (eqs. 5.12–5.13) solved in 2-D (eq. 5.14), each node's z the mean of its local z
  values (z̃); each node needs ≥ 3 others. The spread of a node's local z over the stations is the
  flatness diagnostic (digest 4(b)).

Samples: every sample of a (node, station, device) triple is averaged (the book's 30 s at 1 Hz
mean; σ of the mean from the samples' own cov). Weights: every adjustment weights its rows by the
σ propagated to them (GLS; the book's unweighted FF when the σ are equal). Mirror: the artefact's
devices are coplanar, so a local solve has a twin below the artefact's plane; the node is taken on
the side its +z axis faces (the book's "half-space the nodes face", [D]); procedure 1's references
(a floor of placements) likewise, on the side the node's own boresight looks away from.

Datum: `mscms1-anchored` is in the frame of the stations' poses. The anchor-free ones with
`datum = "fixed"` hold the held sensors the layout contains at their site-file positions (≥ 3
not on one line; 2 in 2-D); with `datum = "free"` only the estimated nodes are solved, with inner
constraints about their site-file positions (an installation drawing's), which also chooses the
MDS layout's reflection.

Covariance [D]: procedures 2 and 3 treat the averaged distances as independent, as the book's
eq. 5.11 does; a node's local position is shared by all its pairs at a station, so that is
optimistic. s0 and the global test say how well the rows fit their σ.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.special import gammaln

from lvmd.calibration import layout
from lvmd.calibration.adjust import W_CRIT, Solution
from lvmd.calibration.mds import embed, orthogonal_fit
from lvmd.calibration.plan import Plan
from lvmd.calibration.stations import Assigned, CalibrationError, assign
from lvmd.distributions import norm_logcdf, norm_logpdf, norm_logsf
from lvmd.geometry import rotation, to_global
from lvmd.site import Site

#: each procedure's necessary condition: the fewest connections a node needs (book §5.5)
MIN_CONNECTIONS = {"mscms1-anchored": 4, "mscms1-free": 4, "mscms1-planar": 3}
#: a node is localised in an artefact frame from at least this many device distances (§5.5.2)
MIN_LOCAL = 3


@dataclass
class Mean:
    """The average of one (node, station, device) triple's samples."""

    d: float
    sigma: float  # of the mean: √(Σσ_k²)/n
    n: int
    std: float  # the samples' spread (0 for one sample)


@dataclass
class Result:
    """What a procedure found: a position and 3×3 covariance per localised estimated node."""

    method: str
    positions: dict[str, np.ndarray]
    cov: dict[str, np.ndarray]
    solutions: list[Solution]
    rows: list[dict]  # one per adjusted row: what it is, its w, redundancy, outlier flag
    connections: dict[str, int]  # |I_i|, estimated nodes
    rejected: dict[str, str]  # node → why it was not localised
    diagnostics: dict = field(default_factory=dict)

    @property
    def chi2(self) -> float:
        return float(sum(s.chi2 for s in self.solutions))

    @property
    def dof(self) -> int:
        return int(sum(s.dof for s in self.solutions))

    @property
    def converged(self) -> bool:
        return bool(self.solutions) and all(s.converged for s in self.solutions)

    @property
    def iterations(self) -> int:
        return max((s.iterations for s in self.solutions), default=0)

    @property
    def s0(self) -> float:
        return float(np.sqrt(self.chi2 / self.dof)) if self.dof > 0 else float("nan")


@lru_cache(maxsize=256)
def median_factor(n: int) -> float:
    """σ(median of n normal samples) / (σ/√n): 1 for n ≤ 2 (the median is the mean), → √(π/2)
    for large n. Odd n = 2k + 1: the variance of the middle order statistic, whose density is
    n!/(k!)² Φᵏ(1 − Φ)ᵏ φ, by quadrature; even n = 2k: of the mean of the two middle ones, from
    their joint density n!/((k−1)!)² Φ(x)ᵏ⁻¹ φ(x) φ(y) (1 − Φ(y))ᵏ⁻¹ on x < y."""
    if n <= 2:
        return 1.0
    if n % 2 == 0:
        k = n // 2
        g = np.linspace(-7.0, 7.0, 1401)
        h = g[1] - g[0]
        lx = (k - 1) * norm_logcdf(g) + norm_logpdf(g)
        ly = (k - 1) * norm_logsf(g) + norm_logpdf(g)
        joint = np.exp(gammaln(n + 1) - 2 * gammaln(k) + lx[:, None] + ly[None, :]) * (
            np.triu(np.ones((len(g),) * 2), 1) + 0.5 * np.eye(len(g))
        )
        m2 = ((g[:, None] + g[None, :]) / 2) ** 2
        return float(np.sqrt(np.sum(m2 * joint) * h * h * n))
    k = (n - 1) // 2
    x = np.linspace(-8.0, 8.0, 8001)
    log_c = gammaln(n + 1) - 2 * gammaln(k + 1)
    dens = np.exp(log_c + k * (norm_logcdf(x) + norm_logsf(x)) + norm_logpdf(x))
    return float(np.sqrt(np.trapezoid(x * x * dens, x) * n))


def average(assigned: Assigned, how: str = "median") -> dict[tuple[str, str, str], Mean]:
    """(node, station, device) → the average of its samples (module docstring): "mean" is the
    book's; "median" (the default, digest 4(e) [REC]) is not pulled by the Cricket's late-cycle
    errors (+k·8.5 mm, a few % of samples) and reflections, which bias a 30-sample mean by
    about a millimetre, ≈ 2σ of that mean."""
    samples: dict[tuple[str, str, str], list[tuple[float, float]]] = defaultdict(list)
    for o, st in assigned.obs:
        if o.kind == "distance":
            samples[(o.sensor, st, o.target or "")].append((float(o.values["d"]), float(o.cov[0, 0])))
    out = {}
    for key, v in samples.items():
        d = np.array([x for x, _ in v])
        var = np.array([s for _, s in v])
        sigma = float(np.sqrt(var.sum()) / len(d))
        centre = float(d.mean()) if how == "mean" else float(np.median(d))
        if how == "median":
            sigma *= median_factor(len(d))
        out[key] = Mean(centre, sigma, len(d), float(d.std(ddof=1)) if len(d) > 1 else 0.0)
    return out


class Mscms1:
    """One MScMS-I calibration: site (the rough node positions), plan, observations."""

    def __init__(self, site: Site, plan: Plan, observations) -> None:
        if plan.method not in MIN_CONNECTIONS:
            raise CalibrationError(f"{plan.source}: method {plan.method!r} is not an MScMS-I procedure")
        self.site, self.plan = site, plan
        if len(plan.bodies) != 1:
            raise CalibrationError(
                f"{plan.source}: an MScMS-I plan has one body, the artefact ({len(plan.bodies)} given)"
            )
        self.body = next(iter(plan.bodies.values()))
        if len(self.body.targets) < MIN_LOCAL:
            raise CalibrationError(
                f"body {self.body.id!r} has {len(self.body.targets)} device(s): an artefact needs ≥ {MIN_LOCAL}"
            )
        self.estimated = plan.estimated(site.sensors)
        wrong = [s for s in self.estimated if site.sensors[s].kind != "distance"]
        if wrong:
            raise CalibrationError(
                f"{plan.source}: MScMS-I procedures locate distance sensors only, not {', '.join(wrong)}"
            )
        if not self.estimated:
            raise CalibrationError(f"{plan.source}: calibration.estimate names no sensor of the site")
        if plan.method == "mscms1-anchored":
            if plan.datum != "fixed":
                raise CalibrationError(
                    f"{plan.source}: mscms1-anchored's frame is the stations' known poses (datum = 'fixed')"
                )
            unknown = [st.id for st in plan.stations if st.pose is None]
            if unknown:
                raise CalibrationError(
                    f"{plan.source}: mscms1-anchored needs every station's `pose` (procedure 1); "
                    f"missing: {', '.join(unknown)}"
                )
        self.held = [s for s in site.sensors if s not in self.estimated and site.sensors[s].kind == "distance"]
        self.assigned = assign(site, plan, observations)
        self.means = average(self.assigned, plan.average)

    def solve(self) -> Result:
        if self.plan.method == "mscms1-anchored":
            return self._anchored()
        return self._anchor_free(planar=self.plan.method == "mscms1-planar")

    # --- procedure 1 --------------------------------------------------------------------------
    def references(self) -> dict[tuple[str, str], np.ndarray]:
        """R_j: every (station, device) in the global frame, from the stations' known poses."""
        out = {}
        for st in self.plan.stations:
            assert st.pose is not None
            R = rotation(*st.pose[3:])
            for label, p in self.body.targets.items():
                out[(st.id, label)] = to_global(R, st.pose[:3], p)
        return out

    def _anchored(self) -> Result:
        refs = self.references()
        res = Result(self.plan.method, {}, {}, [], [], {}, {})
        for node in self.estimated:
            keys = [(st, lab) for (s, st, lab) in self.means if s == node]
            res.connections[node] = len(keys)
            if len(keys) < MIN_CONNECTIONS["mscms1-anchored"]:
                res.rejected[node] = (
                    f"|I_i| = {len(keys)} ≤ 3 reference distances (book eq. 5.3: procedure 1 needs ≥ 4)"
                )
                continue
            P = np.array([refs[k] for k in keys])
            m = [self.means[(node, *k)] for k in keys]
            d = np.array([x.d for x in m])
            facing = -rotation(*self.site.sensors[node].rotation_angles)[:, 2]
            X0 = layout.multilaterate(P, d, facing)
            rows = layout.Rows(np.zeros(len(d), int), 1 + np.arange(len(d)), d, np.array([x.sigma for x in m]))
            sol = layout.adjust(X0[None], rows, fixed=P)
            res.positions[node], res.cov[node] = sol.x.copy(), sol.Q.copy()
            res.solutions.append(sol)
            for k, (st, lab) in enumerate(keys):
                res.rows.append(
                    _row(sol, k, {"kind": "mean_distance", "sensor": node, "station": st, "target": lab, "n": m[k].n})
                )
        return res

    # --- procedures 2 and 3 -------------------------------------------------------------------
    def local_positions(self) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
        """(node, station) → (C_i,k, its 3×3 covariance) in the station's artefact frame, for every
        node with ≥ MIN_LOCAL device distances there (§5.5.2 phase 1, eq. 5.5)."""
        by: dict[tuple[str, str], list[tuple[str, Mean]]] = defaultdict(list)
        for (node, st, lab), m in self.means.items():
            by[(node, st)].append((lab, m))
        out = {}
        up = np.array([0.0, 0.0, 1.0])
        for key, items in sorted(by.items()):
            if len(items) < MIN_LOCAL:
                continue
            P = np.array([self.body.targets[lab] for lab, _ in items])
            d = np.array([m.d for _, m in items])
            rows = layout.Rows(np.zeros(len(d), int), 1 + np.arange(len(d)), d, np.array([m.sigma for _, m in items]))
            sol = layout.adjust(layout.multilaterate(P, d, up)[None], rows, fixed=P)
            if sol.converged and sol.x[2] > 0:
                out[key] = (sol.x.copy(), sol.Q.copy())
        return out

    def pair_distances(self, local, planar: bool) -> tuple[dict[tuple[str, str], tuple[float, int, float]], dict]:
        """(i, j) → (d̃_ij, K, spread): eq. 5.7/5.12 per station, averaged by eq. 5.8/5.13; and
        what their covariance needs: per pair its rows ∂d̃/∂C_i,k (module docstring)."""
        dim = 2 if planar else 3
        at: dict[str, list[str]] = defaultdict(list)
        for node, st in local:
            at[st].append(node)
        per_pair: dict[tuple[str, str], list[tuple[float, str, np.ndarray]]] = defaultdict(list)
        for st, nodes in at.items():
            nodes.sort()
            for a_i, a in enumerate(nodes):
                for b in nodes[a_i + 1 :]:
                    v = (local[(a, st)][0] - local[(b, st)][0])[:dim]
                    dist = float(np.linalg.norm(v))
                    per_pair[(a, b)].append((dist, st, v / max(dist, 1e-12)))
        out, grads = {}, {}
        for pair, v in per_pair.items():
            d = np.array([x for x, _, _ in v])
            out[pair] = (float(d.mean()), len(v), float(d.std()))
            grads[pair] = [(st, u / len(v)) for _, st, u in v]
        return out, grads

    def pair_covariance(self, use: list[tuple[str, str]], grads, local, dim: int) -> np.ndarray:
        """Σ_d̃ = J diag(Q_i,k) Jᵀ: the averaged distances share the local positions they come
        from (a node's C_i,k enters every pair it has at station k), so they are correlated."""
        cols = {key: i for i, key in enumerate(sorted(local))}
        J = np.zeros((len(use), dim * len(cols)))
        for r, (a, b) in enumerate(use):
            for st, g in grads[(a, b)]:
                J[r, dim * cols[(a, st)] : dim * cols[(a, st)] + dim] += g
                J[r, dim * cols[(b, st)] : dim * cols[(b, st)] + dim] -= g
        Q = np.zeros((dim * len(cols), dim * len(cols)))
        for key, i in cols.items():
            Q[dim * i : dim * i + dim, dim * i : dim * i + dim] = local[key][1][:dim, :dim]
        return J @ Q @ J.T

    def _anchor_free(self, planar: bool) -> Result:
        method = self.plan.method
        free = self.plan.datum == "free"
        local = self.local_positions()
        pairs, grads = self.pair_distances(local, planar)
        members = set(self.estimated) if free else set(self.estimated) | set(self.held)
        pairs = {p: v for p, v in pairs.items() if p[0] in members and p[1] in members}
        res = Result(method, {}, {}, [], [], {}, {})
        need = MIN_CONNECTIONS[method]
        nodes = sorted({n for p in pairs for n in p})
        for n in self.estimated:
            if n not in nodes:
                res.rejected[n] = "localised in no artefact frame together with another node"
        while True:  # the necessary condition, until no node falls below it
            count = {n: sum(n in p for p in pairs) for n in nodes}
            low = [n for n in nodes if count[n] < need]
            if not low:
                break
            for n in low:
                if n in self.estimated:
                    res.rejected[n] = f"distances to {count[n]} other node(s) (book §5.5: {method} needs ≥ {need})"
            nodes = [n for n in nodes if n not in low]
            pairs = {p: v for p, v in pairs.items() if p[0] in nodes and p[1] in nodes}
        res.connections = {n: sum(n in p for p in pairs) for n in self.estimated if n in nodes}
        if not any(n in self.estimated for n in nodes):
            return res
        dim = 2 if planar else 3
        X = self._start(nodes, pairs, dim, free)
        unknown = [n for n in nodes if n in self.estimated]
        fixed = [n for n in nodes if n not in self.estimated]
        index = {n: i for i, n in enumerate(unknown)} | {n: len(unknown) + i for i, n in enumerate(fixed)}
        use = [p for p in pairs if p[0] in self.estimated or p[1] in self.estimated]
        a = np.array([index[p[0]] if p[0] in self.estimated else index[p[1]] for p in use])
        b = np.array([index[p[1]] if p[0] in self.estimated else index[p[0]] for p in use])
        cov = self.pair_covariance(use, grads, local, dim)
        rows = layout.Rows(a, b, np.array([pairs[p][0] for p in use]), np.sqrt(np.diag(cov)))
        F = np.array([self.site.sensors[n].position[:dim] for n in fixed]) if fixed else None
        X0 = X[[nodes.index(n) for n in unknown]]
        sol = layout.adjust(X0, rows, fixed=F, free=free, cov=cov)
        res.solutions.append(sol)
        kind = "internode_distance_2d" if planar else "internode_distance"
        _, w, red = layout.row_tests(sol, X0, rows, F, cov)
        for k, p in enumerate(use):
            res.rows.append(
                {
                    "kind": kind,
                    "sensor": p[0],
                    "other": p[1],
                    "stations": pairs[p][1],
                    "w": round(float(w[k]), 4),
                    "redundancy": round(float(red[k]), 4),
                    "outlier": bool(abs(w[k]) > W_CRIT),
                }
            )
        Xs = sol.x.reshape(-1, dim)
        z = self._z_tilde(local, unknown) if planar else {}
        for i, n in enumerate(unknown):
            Q = sol.Q[i * dim : (i + 1) * dim, i * dim : (i + 1) * dim]
            if planar:
                zt, var_z, spread = z[n]
                res.positions[n] = np.array([Xs[i, 0], Xs[i, 1], zt])
                res.cov[n] = np.block([[Q, np.zeros((2, 1))], [np.zeros((1, 2)), np.array([[var_z]])]])
                res.diagnostics.setdefault("local_z_spread_m", {})[n] = spread
            else:
                res.positions[n], res.cov[n] = Xs[i].copy(), Q.copy()
        res.diagnostics["pairs"] = len(use)
        res.diagnostics["local_solves"] = len(local)
        return res

    def _start(self, nodes: list[str], pairs, dim: int, free: bool) -> np.ndarray:
        """The MDS/SMACOF layout of `nodes`, put on their site-file positions by an orthogonal fit
        (a reflection allowed): the held nodes' weigh 10⁶ × the drawing's, so with datum fixed they
        place it and the drawing only breaks their ties (a mirror about their plane)."""
        n = len(nodes)
        D = np.zeros((n, n))
        known = np.zeros((n, n), bool)
        at = {x: i for i, x in enumerate(nodes)}
        for (p, q), (d, *_rest) in pairs.items():
            D[at[p], at[q]] = D[at[q], at[p]] = d
            known[at[p], at[q]] = known[at[q], at[p]] = True
        X = embed(D, known, dim)
        Y = np.array([self.site.sensors[x].position[:dim] for x in nodes])
        w = np.array([1.0 if (free or x in self.estimated) else 1e6 for x in nodes])
        if not free and np.sum(w > 1) < dim:
            raise CalibrationError(
                f"datum = 'fixed' holds the held sensors in the layout, but only {int(np.sum(w > 1))} of them are "
                f"localised with the others ({dim} needed, not on one line); hold more, or use datum = 'free'"
            )
        Q, t = orthogonal_fit(X, Y, w)
        return X @ Q.T + t

    def _z_tilde(self, local, nodes: list[str]) -> dict[str, tuple[float, float, float]]:
        """z̃_i (§5.5.3 step 2): the mean of node i's local z, its variance, and their spread."""
        out = {}
        for n in nodes:
            zs = [(C[2], Q[2, 2]) for (m, _), (C, Q) in local.items() if m == n]
            z = np.array([v for v, _ in zs])
            out[n] = (float(z.mean()), float(sum(q for _, q in zs)) / len(zs) ** 2, float(z.std()))
        return out


def _row(sol: Solution, k: int, what: dict) -> dict:
    return what | {
        "w": round(float(sol.w[k]), 4),
        "redundancy": round(float(sol.redundancy[k]), 4),
        "mdb_sigma": round(float(sol.mdb_sigma[k]), 3),
        "outlier": bool(abs(sol.w[k]) > W_CRIT),
    }
