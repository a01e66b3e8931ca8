"""Method `network` (seed 003): one GLS over every estimated sensor pose, every station's body
pose and the bodies' target coordinates (with their CMM σ as prior), from the observations of the
bodies' targets taken while each station held still.

Assignment (issue 12 contract): an observation belongs to the station whose window holds its
`t_ns`; its `target` is the label of a target of that station's body; every sample is an
independent observation weighted by its own `cov`; a tilt observation counts when its sensor is the
`tilt` of the station's body (its rows: the body's orientation, `equations.tilt_rows`). Observations
outside every window, of a sensor the site does not declare, of a label the body does not have, or
of a kind the method does not use are ignored and counted.

Start: the estimated sensors' site-file poses (an installation drawing's); each station's body
pose from its targets localised by the fusion's own GLS with those poses (a rigid fit, Kabsch),
or the plan's `pose`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from lvmd.calibration.adjust import W_CRIT, Linearized, Problem, Solution, Undetermined, hat_diagonal, solve
from lvmd.calibration.plan import Plan
from lvmd.calibration.starts import distance_cost, resection_pose
from lvmd.calibration.stations import SPIN_SIGMA_RAD, CalibrationError, assign, dof_of, spins
from lvmd.calibration.undetermined import undetermined_error, unstartable_error
from lvmd.fusion import gls
from lvmd.fusion.admission import SUPPORTED_KINDS
from lvmd.fusion.batch import build_batch
from lvmd.fusion.equations import tilt_rows
from lvmd.fusion.rigid import axes, body_rows, rotations
from lvmd.geometry import angles_of, rigid_fit
from lvmd.model import Observation
from lvmd.site import Site

TOL_M, TOL_RAD = 1e-9, 1e-10


@dataclass
class Layout:
    """Where each block of unknowns is in x."""

    sensors: list[str]  # estimated, in order
    sensor_col: dict[str, int]  # first column of the sensor's block (pos, then angles if any)
    stations: list[str]
    station_col: dict[str, int]  # -1: a known pose (held)
    targets: list[tuple[str, str]]  # (body, label) estimated with their prior
    target_col: dict[tuple[str, str], int]
    size: int = 0


@dataclass
class _Group:
    """One kind's assigned observations as arrays, with what each one is of."""

    val: np.ndarray  # (N, m)
    cov: np.ndarray  # (N, m, m)
    sensor: list[str]
    station: list[str]
    target: list[tuple[str, str]]  # (body, label)


class Network:
    """The `network` problem for one site, plan and set of observations."""

    def __init__(self, site: Site, plan: Plan, observations) -> None:
        self.site, self.plan = site, plan
        for st in plan.stations:  # a body whose pose the targets cannot give is refused at once
            if st.pose is None:
                spins(plan.bodies[st.body])
        self.assigned = assign(site, plan, observations)
        plan = self._set_aside_unlocatable(plan, observations)
        est = [s for s in plan.estimated(site.sensors) if site.sensors[s].kind in SUPPORTED_KINDS]
        if not est:
            raise CalibrationError(f"{plan.source}: calibration.estimate names no distance, angular or hybrid sensor")
        seen = set(self.assigned.per_sensor)
        blind = [s for s in est if s not in seen]
        if blind:
            raise CalibrationError(f"no observation of {', '.join(blind)} in any station: they cannot be estimated")
        col = 0
        sensor_col = {}
        for s in est:
            sensor_col[s] = col
            col += dof_of(site.sensors[s].kind)
        station_col = {}
        for st in plan.stations:
            station_col[st.id] = -1 if st.pose is not None else col
            col += 0 if st.pose is not None else 6
        targets, target_col = [], {}
        for b in plan.bodies.values():
            if b.sigma > 0:
                for label in b.targets:
                    targets.append((b.id, label))
                    target_col[(b.id, label)] = col
                    col += 3
        self.layout = Layout(est, sensor_col, [s.id for s in plan.stations], station_col, targets, target_col, col)
        #: stations whose body spins freely about its line of targets (collinear, no inclinometer):
        #: their κ is held near its start by a weak prior (the data say nothing of it)
        self.spin_held = [st.id for st in plan.stations if station_col[st.id] >= 0 and spins(plan.bodies[st.body])]
        self.held = [s for s in site.sensors if s not in sensor_col]
        if plan.datum == "fixed" and not self.held and all(st.pose is None for st in plan.stations):
            raise CalibrationError(
                f"{plan.source}: datum = 'fixed' needs a held sensor or a station with a known pose; "
                "every sensor is estimated (use datum = 'free')"
            )
        self._prepare()

    # --- the observations as arrays, by kind --------------------------------------------------
    def _prepare(self) -> None:
        L, plan = self.layout, self.plan
        self.groups: dict[str, _Group] = {}
        for kind in (*SUPPORTED_KINDS, "tilt"):
            items = [(o, st) for o, st in self.assigned.obs if o.kind == kind]
            if not items:
                continue
            self.groups[kind] = _Group(
                val=np.array([o.vector() for o, _ in items]),
                cov=np.array([np.asarray(o.cov, float) for o, _ in items]),
                sensor=[o.sensor for o, _ in items],
                station=[st for _, st in items],
                target=[(plan.station(st).body, o.target or "") for o, st in items],
            )
        self.n_rows = sum(g.val.size for g in self.groups.values())
        self.n_rows += 3 * len(L.targets) + len(plan.lengths) + len(self.spin_held)
        #: per row, 1 or 0: observations set aside by the robust solve (data snooping)
        self.row_weight = np.ones(self.n_rows)

    def _set_aside_unlocatable(self, plan: Plan, observations) -> Plan:
        """Stations whose body pose cannot be started (no observation of its targets, or none the
        rough poses localise) are set aside with their observations, named in `dropped_stations`
        and counted as ignored; the rest is solved (a live session's first station may have begun
        before the drivers were up)."""
        unknown = [st.id for st in plan.stations if st.pose is None]
        self._starts, self.dropped_stations = self._start_poses(unknown)
        if not self.dropped_stations:
            return plan
        if len(self.dropped_stations) == len(plan.stations):
            raise unstartable_error(self.dropped_stations)
        n_before = len(self.assigned.obs)
        kept = [st for st in plan.stations if st.id not in self.dropped_stations]
        lengths = [ln for ln in plan.lengths if ln.a not in self.dropped_stations and ln.b not in self.dropped_stations]
        plan = replace(plan, stations=kept, lengths=lengths)
        self.plan = plan
        self.assigned = assign(self.site, plan, observations)
        self.assigned.ignored["outside_stations"] -= n_before - len(self.assigned.obs)
        self.assigned.ignored["station_set_aside"] += n_before - len(self.assigned.obs)
        return plan

    # --- parameters ---------------------------------------------------------------------------
    def initial(self) -> np.ndarray:
        """x0 (module docstring)."""
        x = np.zeros(self.layout.size)
        for s, c in self.layout.sensor_col.items():
            cfg = self.site.sensors[s]
            x[c : c + 3] = cfg.position
            if cfg.kind != "distance":
                x[c + 3 : c + 6] = cfg.rotation_angles
        for sid, pose in self._starts.items():
            c = self.layout.station_col.get(sid, -1)
            if c >= 0:
                x[c : c + 6] = pose
        for (b, label), c in self.layout.target_col.items():
            x[c : c + 3] = self.plan.bodies[b].targets[label]
        return x

    def _start_poses(self, station_ids: list[str]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """Each station's body pose from its targets, localised in one batched GLS with the site's
        rough poses, then a rigid fit of the body's target coordinates to them; and the stations
        it cannot start, with why."""
        jobs, owner = [], []
        at: dict[str, dict[str, list[Observation]]] = {}
        for o, st in self.assigned.obs:
            if o.kind in SUPPORTED_KINDS:  # the targets' observations (not the inclinometer's)
                at.setdefault(st, {}).setdefault(o.target or "", []).append(o)
        failed: dict[str, str] = {}
        for sid in station_ids:
            by_label = at.get(sid, {})
            if not by_label:
                failed[sid] = "no observation of its body's targets"
            for label, job in sorted(by_label.items()):
                jobs.append(job)
                owner.append((sid, label))
        out: dict[str, np.ndarray] = {}
        if not jobs:
            return out, failed
        sol = gls.solve(build_batch(self.site, jobs), multistart=False)  # rough poses: a large χ² is expected
        rows_of: dict[str, list[int]] = {}
        for i, (s, _) in enumerate(owner):
            rows_of.setdefault(s, []).append(i)
        for sid in station_ids:
            if sid in failed:
                continue
            body = self.plan.bodies[self.plan.station(sid).body]
            ok = [i for i in rows_of[sid] if sol.status[i] == "ok"]
            pose = None
            if ok:
                R, t = rigid_fit(np.array([body.targets[owner[i][1]] for i in ok]), sol.x[ok])
                pose = np.concatenate([t, angles_of(R)])
            pose = self._better_start(body, pose, at.get(sid, {}))
            if pose is None:
                failed[sid] = "no target could be localised with the site's rough poses"
            else:
                out[sid] = pose
        return out, failed

    def _better_start(self, body, pose: np.ndarray | None, by_label: dict[str, list[Observation]]) -> np.ndarray | None:
        """At a station seen by distance sensors only, the resection start (lvmd.calibration.starts)
        where its distances fit better than the targets' localisation's (or where that failed)."""
        obs = [o for v in by_label.values() for o in v]
        if not obs or any(o.kind != "distance" for o in obs):
            return pose
        drawing = {s: cfg.position for s, cfg in self.site.sensors.items()}
        other = resection_pose(body.targets, obs, drawing)
        if other is None or pose is None:
            return other if other is not None else pose
        better = distance_cost(other, body.targets, obs, drawing) < distance_cost(pose, body.targets, obs, drawing)
        return other if better else pose

    def unpack(self, x: np.ndarray):
        """Every sensor's (position, angles), every station's (position, angles), every target's p."""
        sensors = {}
        for s, cfg in self.site.sensors.items():
            c = self.layout.sensor_col.get(s)
            if c is None:
                sensors[s] = (cfg.position, cfg.rotation_angles)
            else:
                ang = x[c + 3 : c + 6] if cfg.kind != "distance" else cfg.rotation_angles
                sensors[s] = (x[c : c + 3], ang)
        stations = {}
        for st in self.plan.stations:
            c = self.layout.station_col[st.id]
            pose = x[c : c + 6] if c >= 0 or st.pose is None else st.pose
            stations[st.id] = (pose[:3], pose[3:])
        targets = {}
        for b in self.plan.bodies.values():
            for label, p in b.targets.items():
                c = self.layout.target_col.get((b.id, label))
                targets[(b.id, label)] = p if c is None else x[c : c + 3]
        return sensors, stations, targets

    # --- linearisation ------------------------------------------------------------------------
    def linearize(self, x: np.ndarray, whitening: dict | None = None) -> Linearized:
        """Whitened residuals and Jacobian at x; `whitening` (Cholesky factors per kind, from an
        earlier call) holds the weights instead of re-evaluating them at x."""
        sensors, stations, targets = self.unpack(x)
        used: dict[str, np.ndarray] = {}
        L = self.layout
        rows_i: list[np.ndarray] = []
        cols_i: list[np.ndarray] = []
        vals: list[np.ndarray] = []
        es: list[np.ndarray] = []
        row0 = 0
        for kind, g in self.groups.items():
            if kind == "tilt":
                row0 = self._tilt_rows(g, stations, whitening, used, rows_i, cols_i, vals, es, row0)
                continue
            X0 = np.array([sensors[s][0] for s in g.sensor])
            sa = np.array([sensors[s][1] for s in g.sensor])
            Xp = np.array([stations[s][0] for s in g.station])
            pa = np.array([stations[s][1] for s in g.station])
            p = np.array([targets[t] for t in g.target])
            rows = body_rows(kind, g.val, g.cov, X0, sa, Xp, pa, p)
            Lc = np.linalg.cholesky(rows.S) if whitening is None else whitening[kind]
            used[kind] = Lc
            N, m = rows.r.shape
            es.append(np.linalg.solve(Lc, rows.r[..., None])[..., 0].ravel())
            ridx = row0 + np.arange(N * m).reshape(N, m)
            blocks = [
                ([L.sensor_col.get(s, -1) for s in g.sensor], rows.d_sensor_pos, 0),
                ([L.station_col[s] for s in g.station], rows.d_station_pos, 0),
                ([L.station_col[s] for s in g.station], rows.d_station_ang, 3),
                ([L.target_col.get(t, -1) for t in g.target], rows.d_target, 0),
            ]
            if kind != "distance":
                blocks.append(([L.sensor_col.get(s, -1) for s in g.sensor], rows.d_sensor_ang, 3))
            for first_cols, J, offset in blocks:
                first = np.asarray(first_cols)
                use = first >= 0
                if not use.any():
                    continue
                Jw = np.linalg.solve(Lc[use], J[use])  # (n_use, m, 3), whitened
                cols = first[use][:, None, None] + offset + np.arange(3)[None, None, :]
                rws = np.broadcast_to(ridx[use][:, :, None], Jw.shape)
                rows_i.append(rws.ravel())
                cols_i.append(np.broadcast_to(cols, Jw.shape).ravel())
                vals.append(Jw.ravel())
            row0 += N * m
        for (b, label), c in L.target_col.items():  # prior: the body's calibrated coordinates
            sig = self.plan.bodies[b].sigma
            es.append((self.plan.bodies[b].targets[label] - targets[(b, label)]) / sig)
            rows_i.append(row0 + np.arange(3))
            cols_i.append(c + np.arange(3))
            vals.append(np.full(3, 1.0 / sig))
            row0 += 3
        for ln in self.plan.lengths:  # calibrated distances between two stations' body origins
            (Xa, _), (Xb, _) = stations[ln.a], stations[ln.b]
            v = Xa - Xb
            dist = float(np.linalg.norm(v))
            es.append(np.array([(ln.d - dist) / ln.sigma]))
            u = v / max(dist, 1e-300) / ln.sigma
            for sid, sign in ((ln.a, 1.0), (ln.b, -1.0)):
                c = L.station_col[sid]
                if c >= 0:
                    rows_i.append(np.full(3, row0))
                    cols_i.append(c + np.arange(3))
                    vals.append(sign * u)
            row0 += 1
        for sid in self.spin_held:  # a collinear body's free spin: held near its start
            c = L.station_col[sid] + 5
            es.append(np.array([(self._spin0[sid] - x[c]) / SPIN_SIGMA_RAD]))
            rows_i.append(np.array([row0]))
            cols_i.append(np.array([c]))
            vals.append(np.array([1.0 / SPIN_SIGMA_RAD]))
            row0 += 1
        A = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows_i), np.concatenate(cols_i))), shape=(row0, L.size)
        )
        e = np.concatenate(es)
        if not np.all(self.row_weight == 1.0):
            e = e * self.row_weight
            A = sp.diags(self.row_weight) @ A
        return Linearized(e, A.tocsr(), used)

    def _tilt_rows(self, g: _Group, stations, whitening, used, rows_i, cols_i, vals, es, row0: int) -> int:
        """The inclinometer's (roll, pitch) of its frame R_P R_mount at each station (tilt_rows):
        rows on the station's orientation only (a rotation θ = W(α) δα of the body in global axes is
        δ = R_sᵀ θ in the sensor's)."""
        L = self.layout
        pa = np.array([stations[s][1] for s in g.station])
        mount = np.array([self.plan.bodies[b].tilt_rotation for b, _ in g.target])
        Rs = rotations(pa) @ rotations(mount)
        r, d_local = tilt_rows(g.val, Rs)
        J = -d_local @ np.swapaxes(Rs, -1, -2) @ axes(pa)  # ∂(predicted)/∂α_P, (N, 2, 3)
        Lc = np.linalg.cholesky(g.cov) if whitening is None else whitening["tilt"]
        used["tilt"] = Lc
        N = len(r)
        es.append(np.linalg.solve(Lc, r[..., None])[..., 0].ravel())
        first = np.array([L.station_col[s] for s in g.station])
        use = first >= 0
        ridx = row0 + np.arange(N * 2).reshape(N, 2)
        if use.any():
            Jw = np.linalg.solve(Lc[use], J[use])
            cols = first[use][:, None, None] + 3 + np.arange(3)[None, None, :]
            rows_i.append(np.broadcast_to(ridx[use][:, :, None], Jw.shape).ravel())
            cols_i.append(np.broadcast_to(cols, Jw.shape).ravel())
            vals.append(Jw.ravel())
        return row0 + N * 2

    # --- datum --------------------------------------------------------------------------------
    def gauge(self, x: np.ndarray) -> np.ndarray:
        """(u, 6): a common translation and an infinitesimal rotation (about the estimated sensors'
        centroid) of every sensor and station; the bodies' target coordinates do not move."""
        L = self.layout
        G = np.zeros((L.size, 6))
        pos = np.array([x[c : c + 3] for c in L.sensor_col.values()])
        centre = pos.mean(0)

        def block(c: int, position: np.ndarray, angles: np.ndarray | None) -> None:
            G[c : c + 3, :3] = np.eye(3)
            v = position - centre
            G[c : c + 3, 3:] = -np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])  # θ × v
            if angles is not None:
                G[c + 3 : c + 6, 3:] = np.linalg.solve(axes(angles), np.eye(3))

        for s, c in L.sensor_col.items():
            distance = self.site.sensors[s].kind == "distance"
            block(c, x[c : c + 3], None if distance else x[c + 3 : c + 6])
        for c in L.station_col.values():
            if c >= 0:
                block(c, x[c : c + 3], x[c + 3 : c + 6])
        return G

    def constraints(self, x: np.ndarray) -> np.ndarray | None:
        """Inner constraints for datum = 'free' on the gauge directions the data leave free,
        applied to the estimated sensors' blocks (minimum norm of their changes). None if fixed."""
        if self.plan.datum == "fixed":
            return None
        G = self.gauge(x)
        A = self._data_rows(x)
        scale = np.sqrt((A.multiply(A)).sum(axis=0)).A1
        free = []
        for j in range(G.shape[1]):
            g = G[:, j]
            if np.linalg.norm(A @ g) <= 1e-7 * np.linalg.norm(scale * g):
                free.append(j)
        if not free:
            return None
        Gc = G[:, free].copy()
        sensor_rows = np.zeros(self.layout.size, bool)
        for s, c in self.layout.sensor_col.items():
            sensor_rows[c : c + dof_of(self.site.sensors[s].kind)] = True
        Gc[~sensor_rows] = 0.0
        return Gc

    def _data_rows(self, x: np.ndarray):
        """The Jacobian without the spin priors' rows (the last ones): those hold a 5-DoF body's
        free spin where the start put it, not the frame — a rotation of the whole network would
        change the Euler κ they hold, and would look determined by them (weakly, σ 1 rad)."""
        A = self.linearize(x).A
        return A[: A.shape[0] - len(self.spin_held)]

    @cached_property
    def x0(self) -> np.ndarray:
        """The start (`initial`), computed once: the spin priors hold κ at it, the solve starts there."""
        return self.initial()

    @property
    def _spin0(self) -> dict[str, float]:
        return {s: float(self.x0[self.layout.station_col[s] + 5]) for s in self.spin_held}

    def problem(self) -> Problem:
        tol = np.full(self.layout.size, TOL_M)
        for s, c in self.layout.sensor_col.items():
            if self.site.sensors[s].kind != "distance":
                tol[c + 3 : c + 6] = TOL_RAD
        for c in self.layout.station_col.values():
            if c >= 0:
                tol[c + 3 : c + 6] = TOL_RAD
        return Problem(self.x0.copy(), self.linearize, self.constraints, tol)

    def solve(self, max_iter: int = 100, robust: bool = False, max_rounds: int = 10) -> Solution:
        """The adjustment (lvmd.calibration.adjust). `robust`: iterated data snooping — the
        observations whose w-test fails are set aside and the network solved again, until the set
        no longer changes; a set-aside observation is judged by its predicted residual,
        w = e/√(1 + a Q aᵀ), and is readmitted when that passes."""
        problem = self.problem()
        sol = self._solve(problem, max_iter)
        self._check_frame(sol)
        if not robust:
            return sol
        first = (sol.chi2, sol.dof)
        obs_rows = self._observation_rows()
        out = np.zeros(len(obs_rows), bool)
        for _ in range(max_rounds):
            w = self._all_w(sol)
            flagged = np.array([np.any(np.abs(w[r]) > W_CRIT) for r in obs_rows])
            if np.array_equal(flagged, out):
                break
            out = flagged
            self.row_weight[:] = 1.0
            for k in np.nonzero(out)[0]:
                self.row_weight[obs_rows[k]] = 0.0
            problem.x0 = sol.x
            sol = self._solve(problem, max_iter)
        sol.w = self._all_w(sol)
        sol.dof -= int(np.sum(self.row_weight == 0.0))
        sol.s0 = float(np.sqrt(sol.chi2 / sol.dof)) if sol.dof > 0 else float("nan")
        if self.row_weight.min() == 0.0:
            sol.before_snooping = first
        return sol

    def _solve(self, problem: Problem, max_iter: int) -> Solution:
        try:
            return solve(problem, max_iter=max_iter)
        except Undetermined as e:  # a clear message naming what is missing, never the linear algebra's
            raise undetermined_error(self, e.columns) from None

    def _observation_rows(self) -> list[slice]:
        """The rows of each observation, in the order of the groups."""
        out, row = [], 0
        for g in self.groups.values():
            m = g.val.shape[1]
            for _ in range(len(g.val)):
                out.append(slice(row, row + m))
                row += m
        return out

    def _all_w(self, sol: Solution) -> np.ndarray:
        """w of every row: the solver's where the row is used, the predicted residual's where not."""
        w = sol.w.copy()
        off = self.row_weight == 0.0
        if off.any():
            keep = self.row_weight.copy()
            self.row_weight[:] = 1.0
            full = self.linearize(sol.x)
            self.row_weight[:] = keep
            h = hat_diagonal(full.A[np.nonzero(off)[0]], sol.Q)
            w[off] = full.e[off] / np.sqrt(1.0 + h)
        return w

    def _check_frame(self, sol: Solution) -> None:
        if self.plan.datum != "fixed":
            return
        G = self.gauge(sol.x)
        A = self._data_rows(sol.x)
        scale = np.sqrt((A.multiply(A)).sum(axis=0)).A1
        free = [j for j in range(6) if np.linalg.norm(A @ G[:, j]) <= 1e-7 * np.linalg.norm(scale * G[:, j])]
        if free:
            names = ["x", "y", "z", "rotation about x", "rotation about y", "rotation about z"]
            raise CalibrationError(
                "the held sensors do not fix the frame: free "
                + ", ".join(names[j] for j in free)
                + " (hold more sensors, or use datum = 'free')"
            )
