"""Method `cameras`: multi-camera self-calibration from a single marker (book §5.6, after Svoboda
et al. 2005): every camera's 15 parameters — 9 internal (focal length f, principal point c_u c_v,
skew s, Brown distortion k1 k2 p1 p2 k3; the aspect ratio f_v/f_u held at the site's) and 6
external (x, y, z, ω, φ, κ) — and every marker position, by one bundle adjustment of the cameras'
pixels (the observations' raw `u`, `v`) through lvmd.sensors.camera's model:
    e = ((u, v) − project_k(Rᵀ (X − C))) / σ_px,   σ_px² = sigma_px² + 1/12 (integer pixels).

Stations: a one-target body (the marker) gives an unknown point per station; a station with a
known `pose` is a known point (its body's target placed by the pose): the 3-marker artefact's
markers, taken one at a time, are three such stations, and fix frame and scale (datum fixed);
≥ 3 cameras are needed (§5.6). Where Svoboda starts from a projective factorisation, we start
from the site file's intrinsics and the drawing's poses, the markers triangulated by the fusion's
GLS (the observations' θ, φ were made with those intrinsics); outliers (reflections, §5.6 step 2)
are then found by data snooping, set aside and the bundle solved again until the set is stable.

Jacobian: each row depends on one camera and one station, so central differences of the whole
batch, one parameter index at a time across all cameras (15 evaluations) and all stations (3),
give every block exactly (to O(h²)); the model is the driver's own, not a second one.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from lvmd.calibration.adjust import W_CRIT, Linearized, Problem, Solution, Undetermined, solve
from lvmd.calibration.plan import Plan
from lvmd.calibration.stations import Assigned, CalibrationError, assign
from lvmd.calibration.undetermined import bundle_error
from lvmd.fusion import gls
from lvmd.fusion.batch import build_batch
from lvmd.fusion.rigid import rotations
from lvmd.geometry import rotation, to_global
from lvmd.sensors.camera import CameraModel
from lvmd.site import Site

MIN_CAMERAS = 3
#: σ of the priors on the internal parameters about the site's (nominal, factory) values — f as a
#: fraction of itself, c_u, c_v and skew in px, the distortion coefficients — since a single-marker
#: bundle trades a camera's principal point against its rotation and lateral position, and its
#: focal length against its depth, nearly exactly over a 45° field of view; and a 45° lens reaches
#: r ≈ 0.4, where k3 r⁶ < 0.005, so its radial terms trade against each other. Measured without them
#: (6 or 12 cameras, 150–400 marker positions): U(k=2) of the positions 8–20 cm and NEES several
#: times its dof. A module that is not the nominal one by more than these must say so in its
#: `camera` table's values.
MARKER_PRIOR_M = 10.0
INTRINSIC_PRIOR = {"f_rel": 0.02, "c_px": 10.0, "skew_px": 1.0, "k": 1.0}
#: the parameters of a camera, in x and in pose_cov/camera_cov
NAMES = ("x", "y", "z", "omega", "phi", "kappa", "f", "cu", "cv", "skew", "k1", "k2", "p1", "p2", "k3")
STEP = np.array([1e-6] * 3 + [1e-7] * 3 + [1e-3, 1e-3, 1e-3, 1e-4] + [1e-6] * 5)
TOL = np.array([1e-8] * 3 + [1e-9] * 3 + [1e-5, 1e-5, 1e-5, 1e-7] + [1e-9] * 5)


def camera_vector(site: Site, sid: str) -> np.ndarray:
    """The 15 parameters of a camera from the site file (module docstring's order)."""
    s = site.sensors[sid]
    m = CameraModel.from_params(s.params["camera"])
    return np.concatenate([s.position, s.rotation_angles, [m.f[0], m.c[0], m.c[1], m.skew], m.k])


def project(params: np.ndarray, aspect: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of points X (N, 3) by cameras params (N, 15), batched (lvmd.sensors.camera)."""
    R = rotations(params[:, 3:6])
    loc = np.einsum("nji,nj->ni", R, X - params[:, :3])
    x, y = loc[:, 0] / loc[:, 2], loc[:, 1] / loc[:, 2]
    k1, k2, p1, p2, k3 = (params[:, 10 + i] for i in range(5))
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    f, cu, cv, skew = params[:, 6], params[:, 7], params[:, 8], params[:, 9]
    return np.stack([cu + f * xd + skew * yd, cv + f * aspect * yd], axis=-1)


@dataclass
class Layout:
    cameras: list[str]
    camera_col: dict[str, int]
    station_col: dict[str, int]  # -1: a known point
    size: int


class Cameras:
    """The `cameras` problem for one site, plan and set of observations."""

    def __init__(self, site: Site, plan: Plan, observations, priors: bool = True) -> None:
        self.site, self.plan, self.priors = site, plan, priors
        cams = [s for s in plan.estimated(site.sensors) if "camera" in site.sensors[s].params]
        wrong = [s for s in plan.estimated(site.sensors) if s not in cams]
        if wrong:
            raise CalibrationError(
                f"{plan.source}: method cameras estimates cameras only (with a `camera` table), not {', '.join(wrong)}"
            )
        if len(cams) < MIN_CAMERAS:
            raise CalibrationError(
                f"{plan.source}: camera self-calibration needs ≥ {MIN_CAMERAS} cameras (book §5.6); {len(cams)} given"
            )
        for st in plan.stations:
            if len(plan.bodies[st.body].targets) != 1:
                raise CalibrationError(
                    f"station {st.id!r}: method cameras takes one marker per station (a one-target body)"
                )
        if all(st.pose is None for st in plan.stations):
            raise CalibrationError(
                f"{plan.source}: no station with a known `pose`: the 3-marker artefact's markers fix frame and scale"
            )
        self.assigned: Assigned = assign(site, plan, observations)
        rows = [(o, st) for o, st in self.assigned.obs if o.sensor in cams and "u" in o.raw and "v" in o.raw]
        self.assigned.ignored["no_pixels"] += sum(
            1 for o, _ in self.assigned.obs if o.sensor in cams and "u" not in o.raw
        )
        self.held = [s for s in site.sensors if s not in cams]
        self.start_points = self._triangulate(rows)
        dropped = {st.id for st in plan.stations if st.pose is None and st.id not in self.start_points}
        self.assigned.ignored["marker_not_triangulated"] += sum(1 for _, st in rows if st in dropped)
        rows = [(o, st) for o, st in rows if st not in dropped]
        self.dropped_stations = sorted(dropped)
        col = 0
        camera_col = {}
        for s in cams:
            camera_col[s] = col
            col += 15
        station_col = {}
        for st in plan.stations:
            if st.id in dropped:
                continue
            station_col[st.id] = -1 if st.pose is not None else col
            col += 0 if st.pose is not None else 3
        self.layout = Layout(cams, camera_col, station_col, col)
        self.uv = np.array([[float(o.raw["u"]), float(o.raw["v"])] for o, _ in rows])
        self.cam_of = np.array([cams.index(o.sensor) for o, _ in rows])
        self.st_of = [st for _, st in rows]
        self.obs = rows
        models = {s: CameraModel.from_params(site.sensors[s].params["camera"]) for s in cams}
        self.aspect = np.array([models[s].f[1] / models[s].f[0] for s in cams])[self.cam_of]
        self.sigma = np.array([np.sqrt(models[s].sigma_px ** 2 + 1 / 12) for s in cams])[self.cam_of]
        self.weight = np.ones(len(rows))
        self.k0 = np.concatenate([camera_vector(site, s)[6:] for s in cams])
        P = INTRINSIC_PRIOR
        self.prior_sigma = np.concatenate(
            [[P["f_rel"] * camera_vector(site, s)[6], P["c_px"], P["c_px"], P["skew_px"]] + [P["k"]] * 5 for s in cams]
        )
        known_seen = {st for st in self.st_of if plan.station(st).pose is not None}
        if not known_seen:
            raise CalibrationError("no camera saw a marker of known position: nothing fixes frame and scale")

    def known(self, sid: str) -> np.ndarray:
        st = self.plan.station(sid)
        assert st.pose is not None
        p = next(iter(self.plan.bodies[st.body].targets.values()))
        return to_global(rotation(*st.pose[3:]), st.pose[:3], p)

    def _triangulate(self, rows) -> dict[str, np.ndarray]:
        """Each unknown marker from ≥ 2 cameras by the fusion's GLS with the site's cameras (the
        observations' θ, φ were made with its intrinsics); a marker it cannot place is left out."""
        by: dict[str, list] = {}
        for o, st in rows:
            if self.plan.station(st).pose is None:
                by.setdefault(st, []).append(o)
        ids = [st for st, v in by.items() if len({o.sensor for o in v}) >= 2]
        if not ids:
            return {}
        sol = gls.solve(build_batch(self.site, [by[st] for st in ids]), multistart=False)
        return {st: sol.x[i].copy() for i, st in enumerate(ids) if sol.status[i] == "ok"}

    def initial(self) -> np.ndarray:
        """Cameras from the site file; unknown markers as triangulated."""
        x = np.zeros(self.layout.size)
        for s, c in self.layout.camera_col.items():
            x[c : c + 15] = camera_vector(self.site, s)
        for st, c in self.layout.station_col.items():
            if c >= 0:
                x[c : c + 3] = self.start_points[st]
        return x

    def _unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        L = self.layout
        P = np.array([x[L.camera_col[s] : L.camera_col[s] + 15] for s in L.cameras])[self.cam_of]
        X = np.array(
            [
                x[L.station_col[st] : L.station_col[st] + 3] if L.station_col[st] >= 0 else self.known(st)
                for st in self.st_of
            ]
        )
        return P, X

    def residuals(self, P: np.ndarray, X: np.ndarray) -> np.ndarray:
        return ((self.uv - project(P, self.aspect, X)) / self.sigma[:, None]) * self.weight[:, None]

    def linearize(self, x: np.ndarray, whitening=None) -> Linearized:
        P, X = self._unpack(x)
        e = self.residuals(P, X)
        n = len(e)
        rows, cols, vals = [], [], []
        cam_first = np.array([self.layout.camera_col[s] for s in self.layout.cameras])[self.cam_of]
        st_first = np.array([self.layout.station_col[s] for s in self.st_of])
        for j in range(15):  # ∂e/∂(parameter j of each row's camera)
            d = np.zeros_like(P)
            d[:, j] = STEP[j]
            g = (self.residuals(P + d, X) - self.residuals(P - d, X)) / (2 * STEP[j])
            rows.append(np.repeat(np.arange(n), 2) * 2 + np.tile([0, 1], n))
            cols.append(np.repeat(cam_first + j, 2))
            vals.append(g.ravel())
        free = st_first >= 0
        for j in range(3):
            d = np.zeros_like(X)
            d[:, j] = 1e-6
            g = (self.residuals(P, X + d) - self.residuals(P, X - d)) / 2e-6
            idx = np.nonzero(free)[0]
            rows.append(np.repeat(idx, 2) * 2 + np.tile([0, 1], len(idx)))
            cols.append(np.repeat(st_first[free] + j, 2))
            vals.append(g[free].ravel())
        # e = (observed − predicted)/σ: its derivative is minus the whitened prediction's
        vals = [-v for v in vals]
        # the internal parameters' priors about the site's values (INTRINSIC_PRIOR; none if not priors)
        first = np.array([self.layout.camera_col[s] for s in self.layout.cameras])
        prior_cols = (first[:, None] + np.arange(6, 15)).ravel() if self.priors else np.zeros(0, int)
        m = len(prior_cols)
        sig = self.prior_sigma[:m]
        rows.append(2 * n + np.arange(m))
        cols.append(prior_cols)
        vals.append(1.0 / sig)
        e_prior = (self.k0[:m] - x[prior_cols]) / sig
        # a vague prior (σ MARKER_PRIOR_M about the start) on every unknown marker: nil where its
        # cameras place it, it holds a marker whose views snooping set aside below two
        mcols = np.array(
            [c + j for c in self.layout.station_col.values() if c >= 0 and self.priors for j in range(3)], int
        )
        rows.append(2 * n + m + np.arange(len(mcols)))
        cols.append(mcols)
        vals.append(np.full(len(mcols), 1.0 / MARKER_PRIOR_M))
        e_prior = np.concatenate([e_prior, (self.x_start[mcols] - x[mcols]) / MARKER_PRIOR_M])
        m += len(mcols)
        A = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * n + m, self.layout.size)
        )
        return Linearized(np.concatenate([e.ravel(), e_prior]), A)

    @cached_property
    def x_start(self) -> np.ndarray:
        """The start (`initial`), once: the markers' vague priors hold them about it."""
        return self.initial()

    def problem(self) -> Problem:
        tol = np.concatenate(
            [TOL] * len(self.layout.cameras) + [np.full(self.layout.size - 15 * len(self.layout.cameras), 1e-8)]
        )
        return Problem(self.x_start.copy(), self.linearize, lambda x: None, tol)

    def solve(self, max_iter: int = 200, max_rounds: int = 10) -> Solution:
        """The bundle, then data snooping: observations whose w-test fails are set aside and the
        bundle solved again (from its solution) until the set no longer changes."""
        problem = self.problem()
        sol = self._solve(problem, max_iter)
        out = np.zeros(len(self.obs), bool)
        for _ in range(max_rounds):
            flagged = self._flag(np.abs(self._w(sol)).max(axis=1), out)
            if np.array_equal(flagged, out):
                break
            out = flagged
            self.weight = np.where(out, 0.0, 1.0)
            problem.x0 = sol.x
            sol = self._solve(problem, max_iter)
        # the set-aside rows, and the markers' vague priors (regularisers, not information: their
        # residuals are ≈ 0, and counted they would pull s0 down), leave the dof
        sol.dof -= 2 * int(out.sum()) + (
            3 * sum(c >= 0 for c in self.layout.station_col.values()) if self.priors else 0
        )
        sol.s0 = float(np.sqrt(sol.chi2 / sol.dof)) if sol.dof > 0 else float("nan")
        self.outliers = out
        return sol

    def _solve(self, problem: Problem, max_iter: int) -> Solution:
        try:
            return solve(problem, max_iter=max_iter)
        except Undetermined as e:  # named, never the linear algebra's "exactly singular"
            L = self.layout
            blocks = [(c, 15, "camera", s) for s, c in L.camera_col.items()]
            blocks += [(c, 3, "marker station", st) for st, c in L.station_col.items() if c >= 0]
            raise bundle_error(
                blocks,
                e.columns,
                "Each camera needs markers it sees together with other cameras at several stations; walk "
                "the marker through more of its field of view.",
            ) from None

    def _flag(self, w: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Baarda's snooping per marker, cumulative: a set-aside view stays aside while its |w|
        exceeds W_CRIT (it returns when it no longer does); of the marker's views still in, those
        above W_CRIT go while ≥ 2 good ones stay, else only the worst (a bad view spreads its error
        over the marker's few other rows); a marker left with two views that disagree loses both
        (which one is bad cannot be told)."""
        flagged = out & (w > W_CRIT)
        by: dict[str, list[int]] = {}
        for i, st in enumerate(self.st_of):
            by.setdefault(st, []).append(i)
        for idx in by.values():
            live = np.array([i for i in idx if not flagged[i]])
            if not len(live):
                continue
            bad = live[w[live] > W_CRIT]
            if not len(bad):
                continue
            if len(live) <= 2:
                flagged[live] = True
            elif len(live) - len(bad) >= 2:
                flagged[bad] = True
            else:
                flagged[live[np.argmax(w[live])]] = True
        return flagged

    def _w(self, sol: Solution) -> np.ndarray:
        """(N, 2) standardised residuals: the solver's where the row is used, the set-aside rows'
        own residual in σ where not (its predicted w would need one more solve; ≥ |e| anyway)."""
        w = sol.w[: 2 * len(self.obs)].reshape(-1, 2).copy()
        off = self.weight == 0.0
        if off.any():
            keep = self.weight
            self.weight = np.ones(len(self.obs))
            P, X = self._unpack(sol.x)
            w[off] = self.residuals(P, X)[off]
            self.weight = keep
        return w
