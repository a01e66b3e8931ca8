"""What a calibration writes (issue 12 contract; docs/calibration.md): the site file with each
estimated sensor's new pose, its `pose_cov` and the calibration's id, and the JSON report."""

from __future__ import annotations

import copy
import math
from datetime import UTC, datetime
from typing import Any

import numpy as np

from lvmd import __version__
from lvmd.calibration.adjust import W_CRIT, Solution
from lvmd.calibration.guidance import Guidance
from lvmd.calibration.network import Network
from lvmd.calibration.stations import dof_of
from lvmd.fusion.rigid import rotations
from lvmd.geometry import angles_of

#: correlations between estimated sensor parameters reported above this
CORRELATION_REPORTED = 0.9


def _norm_angles(a: np.ndarray) -> list[float]:
    """(ω, φ, κ) with ω, κ in (−π, π], φ in [−π/2, π/2] (the same rotation)."""
    return [float(v) for v in angles_of(rotations(np.asarray(a)[None])[0])]


def calibrated_site(net: Network, sol: Solution) -> dict[str, Any]:
    """The site document with every estimated sensor's `position`, `rotation`, `pose_cov` and
    `calibration`; a distance sensor keeps its rotation (it only says where the sensor faces)."""
    doc = copy.deepcopy(net.site.document)
    L = net.layout
    for table in doc.get("sensor", []):
        sid = table.get("id")
        c = L.sensor_col.get(sid)
        if c is None:
            continue
        k = dof_of(net.site.sensors[sid].kind)
        table["position"] = [float(v) for v in sol.x[c : c + 3]]
        if k == 6:
            table["rotation"] = _norm_angles(sol.x[c + 3 : c + 6])
        table["pose_cov"] = [[float(v) for v in row] for row in sol.Q[c : c + k, c : c + k]]
        table["calibration"] = net.plan.id
    return doc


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
    guidance = _guidance(net)
    return {
        "schema": "lvm.calibration/1",
        "calibration": net.plan.id,
        "method": net.plan.method,
        "datum": net.plan.datum,
        "datum_defect": sol.datum_defect,
        "converged": sol.converged,
        "iterations": sol.iterations,
        "s0": sol.s0,
        "chi2": sol.chi2,
        "dof": sol.dof,
        "global_test": sol.global_test(alpha),
        "held_sensors": net.held,
        "sensors": sensors,
        "stations": stations,
        "observations": observations,
        "outliers": sum(o["outlier"] for o in observations),
        "correlations_above_0_9": strong,
        "ignored": dict(net.assigned.ignored),
        "guidance": guidance,
        "log": sol.log,
        "lvmd": __version__,
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
    }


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


def _guidance(net: Network) -> dict[str, Any]:
    """Seed 003 eq. 8's counters at the end, and the first station after which they sufficed."""
    L = net.layout
    guide = Guidance({s: net.site.sensors[s].kind for s in L.sensor_col})
    determined_after = None
    by_station: dict[str, list] = {}
    for o, station_id in net.assigned.obs:
        by_station.setdefault(station_id, []).append(o)
    for station in sorted(net.plan.stations, key=lambda s: s.t_start_ns):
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
