"""Observations to stations (issue 12 contract) and what a station's body can give: the assignment
of every observation to the station whose window holds it, seed 003 eq. 8's dof per sensor, the
5-DoF bodies (targets on one line), and the rigid fit that starts a station's pose."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from lvmd.calibration.plan import Plan
from lvmd.errors import LvmdError
from lvmd.fusion.admission import SUPPORTED_KINDS
from lvmd.model import Observation
from lvmd.site import Site


class CalibrationError(LvmdError, ValueError):
    """A calibration that cannot be set up or solved (says why)."""


@dataclass
class Assigned:
    obs: list[tuple[Observation, str]]  # (observation, station id)
    ignored: Counter = field(default_factory=Counter)
    per_sensor: Counter = field(default_factory=Counter)  # scalar equations per sensor (m of eq. 8)


def assign(site: Site, plan: Plan, observations) -> Assigned:
    """Observations to stations (module docstring); the rest counted by reason."""
    out = Assigned([])
    for o in observations:
        st = plan.station_at(o.t_ns)
        if st is None:
            out.ignored["outside_stations"] += 1
        elif o.sensor not in site.sensors:
            out.ignored["unknown_sensor"] += 1
        elif o.kind == "tilt":
            if plan.bodies[st.body].tilt == o.sensor:
                out.obs.append((o, st.id))
            else:
                out.ignored["tilt_not_on_the_body"] += 1
        elif o.kind not in SUPPORTED_KINDS:
            out.ignored[f"kind_{o.kind}"] += 1
        elif o.target not in plan.bodies[st.body].targets:
            out.ignored["unknown_target"] += 1
        else:
            out.obs.append((o, st.id))
            out.per_sensor[o.sensor] += len(o.components)
    return out


SPIN_SIGMA_RAD = 1.0


def spins(body) -> bool:
    """A body whose targets lie on one line and that has no inclinometer: its pose has 5 DoF. The
    line must be the body's z axis (x = y = 0), so the free spin is its κ (R = Rx Ry Rz)."""
    P = np.array(list(body.targets.values()))
    if len(P) == 1:
        raise CalibrationError(
            f"body {body.id!r} has one target: its orientation at a station is not determined "
            "(give it more targets, or the stations' poses)"
        )
    if body.tilt is not None or np.linalg.matrix_rank(P - P.mean(0), tol=1e-9) >= 2:
        return False
    if np.abs(P[:, :2]).max() > 1e-12:
        raise CalibrationError(
            f"body {body.id!r}: its targets are collinear but not on its z axis (x = y = 0); put them "
            "there, or give the body an inclinometer, so its spin can be held"
        )
    return True


def dof_of(kind: str) -> int:
    """Seed 003 eq. 8's dof: 3 for a distance sensor, 6 for angular and hybrid ones."""
    return 3 if kind == "distance" else 6
