"""What a calibration writes (issue 12 contract; docs/calibration.md): the site file with each
estimated sensor's new pose, its `pose_cov` and the calibration's id, and the JSON report."""

from __future__ import annotations

import copy
import itertools
import math
from datetime import UTC, datetime
from typing import Any

import numpy as np

from lvmd import __version__
from lvmd.calibration.adjust import W_CRIT, Solution, global_test
from lvmd.calibration.cameras import NAMES, Cameras
from lvmd.calibration.guidance import Guidance
from lvmd.calibration.mscms1 import Mscms1, Result
from lvmd.calibration.network import Network
from lvmd.calibration.stations import dof_of
from lvmd.fusion.rigid import rotations
from lvmd.geometry import angles_of

#: correlations between estimated sensor parameters reported above this
CORRELATION_REPORTED = 0.9


def _norm_angles(a: np.ndarray) -> list[float]:
    """(ω, φ, κ) with ω, κ in (−π, π], φ in [−π/2, π/2] (the same rotation)."""
    return [float(v) for v in angles_of(rotations(np.asarray(a)[None])[0])]


def _write_poses(site_document: dict[str, Any], poses: dict[str, tuple], calibration_id: str) -> dict[str, Any]:
    """A copy of the site document with each sensor of `poses` (id → position, rotation or None,
    pose_cov) given its new pose, its pose_cov and the calibration's id."""
    doc = copy.deepcopy(site_document)
    for table in doc.get("sensor", []):
        got = poses.get(table.get("id"))
        if got is None:
            continue
        position, rot, cov = got
        table["position"] = [float(v) for v in position]
        if rot is not None:
            table["rotation"] = _norm_angles(rot)
        table["pose_cov"] = [[float(v) for v in row] for row in cov]
        table["calibration"] = calibration_id
    return doc


def calibrated_site(net: Network, sol: Solution) -> dict[str, Any]:
    """The site document with every estimated sensor's `position`, `rotation`, `pose_cov` and
    `calibration`; a distance sensor keeps its rotation (it only says where the sensor faces)."""
    poses = {}
    for sid, c in net.layout.sensor_col.items():
        k = dof_of(net.site.sensors[sid].kind)
        poses[sid] = (sol.x[c : c + 3], sol.x[c + 3 : c + 6] if k == 6 else None, sol.Q[c : c + k, c : c + k])
    return _write_poses(net.site.document, poses, net.plan.id)


def mscms1_site(m: Mscms1, res: Result) -> dict[str, Any]:
    """The site document with every localised node's position, 3×3 pose_cov and calibration id."""
    return _write_poses(m.site.document, {s: (res.positions[s], None, res.cov[s]) for s in res.positions}, m.plan.id)


def cameras_site(cal: Cameras, sol: Solution) -> dict[str, Any]:
    """The site document with every camera's new pose, 6×6 pose_cov, calibration id and its
    `camera` table's f, c, skew and k replaced by the estimates (the aspect ratio kept)."""
    poses = {
        s: (sol.x[c : c + 3], sol.x[c + 3 : c + 6], sol.Q[c : c + 6, c : c + 6])
        for s, c in cal.layout.camera_col.items()
    }
    doc = _write_poses(cal.site.document, poses, cal.plan.id)
    for table in doc.get("sensor", []):
        c = cal.layout.camera_col.get(table.get("id"))
        if c is None:
            continue
        cam = dict(table["camera"])
        f, cu, cv, skew = (float(v) for v in sol.x[c + 6 : c + 10])
        aspect = float(cam["f"][1]) / float(cam["f"][0])
        cam.update(f=[f, f * aspect], c=[cu, cv], skew=skew, k=[float(v) for v in sol.x[c + 10 : c + 15]])
        table["camera"] = cam
    return doc


def cameras_report(cal: Cameras, sol: Solution, alpha: float = 0.05) -> dict[str, Any]:
    """The report of method cameras: the contract's keys, and per camera its 9 internal
    parameters with their σ (NAMES' order)."""
    sensors = {}
    for sid, c in cal.layout.camera_col.items():
        Q = sol.Q[c : c + 15, c : c + 15]
        sig = np.sqrt(np.maximum(np.diag(Q), 0.0))
        m = int(cal.assigned.per_sensor[sid])
        sensors[sid] = {
            "position": [float(v) for v in sol.x[c : c + 3]],
            "rotation": _norm_angles(sol.x[c + 3 : c + 6]),
            "U_position_k2_m": float(2 * math.sqrt(max(np.trace(Q[:3, :3]), 0.0))),
            "sigma_angles_rad": [float(v) for v in sig[3:6]],
            "internal": {n: float(sol.x[c + j]) for j, n in enumerate(NAMES) if j >= 6},
            "sigma_internal": {n: float(sig[j]) for j, n in enumerate(NAMES) if j >= 6},
            "m": m,
            "dof": 15,
            "m_per_dof": m / 15,
        }
    w = np.abs(cal._w(sol)).max(axis=1)
    rows = [
        {
            "sensor": o.sensor,
            "station": st,
            "kind": "pixels",
            "w": round(float(w[i]), 4),
            "outlier": bool(cal.outliers[i]),
        }
        for i, (o, st) in enumerate(cal.obs)
    ]
    return (
        _header(cal.plan, sol.converged, sol.iterations, sol.s0, sol.chi2, sol.dof, 0, alpha)
        | {
            "held_sensors": cal.held,
            "sensors": sensors,
            "stations": {},
            "dropped_stations": cal.dropped_stations,
            "observations": rows,
            "outliers": int(cal.outliers.sum()),
            "correlations_above_0_9": [],
            "ignored": dict(cal.assigned.ignored),
            "guidance": _guidance(cal.site, cal.plan, cal.assigned, cal.layout.cameras),
            "log": sol.log,
        }
        | _stamp()
    )


def _header(
    plan,
    converged: bool,
    iterations: int,
    s0: float,
    chi2: float,
    dof: int,
    defect: int,
    alpha: float,
    test: dict | None = None,
) -> dict:
    return {
        "schema": "lvm.calibration/1",
        "calibration": plan.id,
        "method": plan.method,
        "datum": plan.datum,
        "datum_defect": defect,
        "converged": converged,
        "iterations": iterations,
        "s0": s0,
        "chi2": chi2,
        "dof": dof,
        "global_test": test or global_test(chi2, dof, alpha),
    }


def _stamp() -> dict:
    return {"lvmd": __version__, "date": datetime.now(UTC).isoformat(timespec="seconds")}


def mscms1_report(m: Mscms1, res: Result, alpha: float = 0.05) -> dict[str, Any]:
    """The report of an MScMS-I procedure: the contract's keys, with the averaged rows the
    procedure adjusted as its observations, the nodes rejected by the necessary conditions and
    the procedure's diagnostics (for mscms1-planar the local-z spread: the flatness check)."""
    sensors = {}
    for sid, X in res.positions.items():
        Q = res.cov[sid]
        sensors[sid] = {
            "position": [float(v) for v in X],
            "rotation": None,
            "U_position_k2_m": float(2 * math.sqrt(max(np.trace(Q), 0.0))),
            "sigma_angles_rad": [],
            "m": int(m.assigned.per_sensor[sid]),
            "dof": 3,
            "m_per_dof": m.assigned.per_sensor[sid] / 3,
            "connections": res.connections.get(sid, 0),
        }
    defect = sum(s.datum_defect for s in res.solutions)
    stations = {
        st.id: {"pose": [float(v) for v in st.pose], "known": True}
        for st in m.plan.stations
        if st.pose is not None and m.plan.method == "mscms1-anchored"
    }
    return (
        _header(m.plan, res.converged, res.iterations, res.s0, res.chi2, res.dof, defect, alpha)
        | {
            "held_sensors": m.held,
            "sensors": sensors,
            "rejected": res.rejected,
            "stations": stations,
            "observations": res.rows,
            "outliers": sum(r["outlier"] for r in res.rows),
            "correlations_above_0_9": [],
            "ignored": dict(m.assigned.ignored),
            "guidance": _guidance(m.site, m.plan, m.assigned, m.estimated),
            "diagnostics": res.diagnostics,
            "timing": _timing(m.plan),
            "log": [s.log[-1] for s in res.solutions][:1],
        }
        | _stamp()
    )


def _timing(plan) -> dict:
    """The session's timing as the plan's windows say it (book Table 5.1's quantities)."""
    st = sorted(plan.stations, key=lambda s: s.t_start_ns)
    dwell = [(s.t_end_ns - s.t_start_ns) / 1e9 for s in st]
    gaps = [(b.t_start_ns - a.t_end_ns) / 1e9 for a, b in itertools.pairwise(st)]
    return {
        "stations": len(st),
        "dwell_s": float(np.mean(dwell)),
        "handling_s": float(np.mean(gaps)) if gaps else 0.0,
        "acquisition_min": (st[-1].t_end_ns - st[0].t_start_ns) / 60e9,
    }


def report(net: Network, sol: Solution, alpha: float = 0.05) -> dict[str, Any]:
    """The report (issue 12 contract): method, datum, convergence, s0, χ², dof and the global test,
    per sensor U(k=2) and m/dof, per station the body pose and covariance, per observation the
    standardised residual, redundancy number and outlier flag, correlations above 0.9, ignored counts."""
    L = net.layout
    sensors = {}
    for sid, c in L.sensor_col.items():
        k = dof_of(net.site.sensors[sid].kind)
        Qs = sol.Q[c : c + k, c : c + k]
        sensors[sid] = {
            "position": [float(v) for v in sol.x[c : c + 3]],
            "rotation": _norm_angles(sol.x[c + 3 : c + 6]) if k == 6 else None,
            "U_position_k2_m": float(2 * math.sqrt(max(np.trace(Qs[:3, :3]), 0.0))),
            "sigma_angles_rad": [float(math.sqrt(max(Qs[i, i], 0.0))) for i in range(3, k)],
            "m": int(net.assigned.per_sensor[sid]),
            "dof": k,
            "m_per_dof": net.assigned.per_sensor[sid] / k,
        }
    stations = {}
    for st in net.plan.stations:
        c = L.station_col[st.id]
        if c < 0 and st.pose is not None:
            stations[st.id] = {"pose": [float(v) for v in st.pose], "known": True}
            continue
        stations[st.id] = {
            "pose": [float(v) for v in sol.x[c : c + 3]] + _norm_angles(sol.x[c + 3 : c + 6]),
            "pose_cov": [[float(v) for v in row] for row in sol.Q[c : c + 6, c : c + 6]],
            "known": False,
        }
    observations = _observation_table(net, sol)
    strong = _correlations(net, sol)
    guidance = _guidance(net.site, net.plan, net.assigned, list(net.layout.sensor_col))
    return (
        _header(
            net.plan,
            sol.converged,
            sol.iterations,
            sol.s0,
            sol.chi2,
            sol.dof,
            sol.datum_defect,
            alpha,
            sol.global_test(alpha),
        )
        | {
            "held_sensors": net.held,
            "dropped_stations": net.dropped_stations,
            "sensors": sensors,
            "stations": stations,
            "observations": observations,
            "outliers": sum(o["outlier"] for o in observations),
            # with `robust` (the plan's default) the outliers were set aside and the network solved
            # again without them (iterated data snooping, Network.solve)
            "robust": net.plan.robust,
            "set_aside_rows": int(np.count_nonzero(net.row_weight == 0.0)),
            "correlations_above_0_9": strong,
            "ignored": dict(net.assigned.ignored),
            "guidance": guidance,
            "log": sol.log,
        }
        | _stamp()
    )


def _observation_table(net: Network, sol: Solution) -> list[dict[str, Any]]:
    """Per observation: its rows' w, redundancy numbers and MDB, and whether it is an outlier."""
    observations = []
    row = 0
    for kind, g in net.groups.items():
        m = g.val.shape[1]
        for i in range(len(g.val)):
            w = sol.w[row : row + m]
            observations.append(
                {
                    "sensor": g.sensor[i],
                    "station": g.station[i],
                    "target": g.target[i][1],
                    "kind": kind,
                    "w": [round(float(v), 4) for v in w],
                    "redundancy": [round(float(v), 4) for v in sol.redundancy[row : row + m]],
                    "mdb_sigma": [round(float(v), 3) for v in sol.mdb_sigma[row : row + m]],
                    "outlier": bool(np.any(np.abs(w) > W_CRIT)),
                }
            )
            row += m
    return observations


def _correlations(net: Network, sol: Solution) -> list[dict[str, Any]]:
    """Pairs of estimated sensor parameters correlated above CORRELATION_REPORTED."""
    L = net.layout
    cols = [(sid, j) for sid, c in L.sensor_col.items() for j in range(dof_of(net.site.sensors[sid].kind))]
    idx = [L.sensor_col[sid] + j for sid, j in cols]
    Qs = sol.Q[np.ix_(idx, idx)]
    d = np.sqrt(np.maximum(np.diag(Qs), 1e-300))
    corr = Qs / np.outer(d, d)
    names = ["x", "y", "z", "omega", "phi", "kappa"]
    strong = [
        {
            "a": f"{cols[i][0]}.{names[cols[i][1]]}",
            "b": f"{cols[j][0]}.{names[cols[j][1]]}",
            "r": round(float(corr[i, j]), 4),
        }
        for i in range(len(cols))
        for j in range(i + 1, len(cols))
        if abs(corr[i, j]) > CORRELATION_REPORTED
    ]
    return strong


def _guidance(site, plan, assigned, estimated: list[str]) -> dict[str, Any]:
    """Seed 003 eq. 8's counters at the end, and the first station after which they sufficed."""
    guide = Guidance({s: site.sensors[s].kind for s in estimated})
    determined_after = None
    by_station: dict[str, list] = {}
    for o, station_id in assigned.obs:
        by_station.setdefault(station_id, []).append(o)
    for station in sorted(plan.stations, key=lambda s: s.t_start_ns):
        for o in by_station.get(station.id, []):
            guide.add(o.sensor, len(o.components))
        if determined_after is None and guide.determined():
            determined_after = station.id
    return {
        "t": guide.t,
        "missing": guide.missing(),
        "determined_after_station": determined_after,
        "line": guide.line(),
    }
