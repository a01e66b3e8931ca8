"""Scenario `mscms1-probe-cal`: a calibration session of the MScMS-I room through the real Cricket
protocol (book §5.5; issue 12). The 16 ceiling beacons' site-file positions are off like an
installation drawing's (±50 mm, uniform) except three held ones (us-01, us-04, us-13: the datum);
the probe is held still at stations and moved between them, so `lvmd calibrate --live` can take
the stations from its listeners A and B.

`--plan-out` gets the calibration plan (method network, the probe as a body with A and B on its z
axis, one station per hold, its window 1 s inside the hold) and `--truth-out` the truth (every
beacon's true position, every station's true probe pose), both written when the simulation starts,
since the stations' windows are wall-clock times."""

from __future__ import annotations

import copy
import math
import time

import numpy as np

from sims.cricket import CricketRunner, CricketSimulator, mscms1_world, site_document
from sims.session_files import write_session_files
from sims.world import ProbeMotion

HELD = ("us-01", "us-04", "us-13")
PERTURB_M = 0.05
HOLD_S, MARGIN_S = 4.0, 1.0
#: the stations: under the beacon columns, between the beacon rows, so that every beacon is heard
#: from at least two stations (a listener hears the beacons within ≈ 0.8–1.5 m of it horizontally)
STATION_XY = [
    (x + dx, y) for y, dx in ((0.9, -0.35), (2.5, 0.35), (4.1, -0.35)) for x in (0.75, 2.25, 3.75, 5.25)
]  # three rows, staggered: no beacon sees its stations on one line (a mirror-prone geometry)


class StationMotion(ProbeMotion):
    """ProbeMotion through STATION_XY in turn (then round again) instead of random poses."""

    def _random_pose(self, rng, near=None):
        k = getattr(self, "_k", 0)
        self._k = k + 1
        x, y = STATION_XY[k % len(STATION_XY)]
        tilt, az = math.radians(rng.uniform(3, self.max_tilt_deg)), rng.uniform(0, 2 * math.pi)
        A = np.array([x, y, self.height + rng.uniform(-0.1, 0.1)])
        return A, np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])


def _angles_of_axis(axis: np.ndarray) -> list[float]:
    """(ω, φ, 0) with R e_z = axis (R = Rx(ω) Ry(φ)): R e_z = [sin φ, −sin ω cos φ, cos ω cos φ]."""
    phi = math.asin(max(-1.0, min(1.0, float(axis[0]))))
    omega = math.atan2(-float(axis[1]), float(axis[2]))
    return [omega, phi, 0.0]


class CalRunner(CricketRunner):
    """Runs the Cricket simulator and, as it starts, writes the plan and the truth."""

    def __init__(self, sim: CricketSimulator, world, truth_doc: dict, plan_out: str | None, truth_out: str | None):
        super().__init__(sim, world)
        self.truth_doc = truth_doc
        self.plan_out, self.truth_out = plan_out, truth_out

    def stations(self, t0_ns: int, duration_s: float) -> list[dict]:
        m = self.world.motion
        m._build(duration_s)
        out: list[dict] = []
        for t0, A0, ax0, A1, _, dur in m._legs:
            if not np.array_equal(A0, A1) or t0 + dur > duration_s or dur < 2 * MARGIN_S + 1:
                continue
            pose = m.pose(t0 + dur / 2)
            out.append(
                {
                    "id": f"s{len(out) + 1}",
                    "body": "probe",
                    "t_start_ns": t0_ns + int((t0 + MARGIN_S) * 1e9),
                    "t_end_ns": t0_ns + int((t0 + dur - MARGIN_S) * 1e9),
                    "truth": [*map(float, pose.V), *_angles_of_axis(ax0)],
                }
            )
        return out

    def run(self, stop, duration_s=None, site="mscms1-probe-cal") -> None:
        t0_ns = time.time_ns()
        # one station per position of the walk; the holds after it are for measuring on the result
        stations = self.stations(t0_ns, duration_s or 60.0)[: len(STATION_XY)]
        m = self.world.motion
        plan = {
            "calibration": {
                "method": "network",
                "id": "mscms1-probe-cal",
                "estimate": [b.sensor_id for b in self.world.beacons if b.sensor_id not in HELD],
                "datum": "fixed",
                "body": [{"id": "probe", "targets": {"A": [0.0, 0.0, m.d_AV], "B": [0.0, 0.0, m.d_AV - m.d_AB]}}],
                "station": [{k: v for k, v in s.items() if k != "truth"} for s in stations],
            }
        }
        truth = {
            "site": {"name": site},
            "sensor": [{"id": b.sensor_id, "position": [float(v) for v in b.position]} for b in self.world.beacons],
            "station": [{"id": s["id"], "pose": s["truth"]} for s in stations],
        }
        write_session_files("mscms1-probe-cal", self.plan_out, plan, self.truth_out, truth)
        self.sim.run(stop, duration_s=duration_s, site=site, t0_ns=t0_ns)


def build(directory: str, endpoint: str, seed: int, clean: bool, plan_out: str | None, truth_out: str | None):
    """(site document with drawing-like beacon positions, runner, transports)."""
    motion = StationMotion(hold_s=HOLD_S, speed=1.0, seed=seed)
    world = mscms1_world(seed=seed, clean=clean, motion=motion)
    sim = CricketSimulator(world, directory)
    truth_doc = site_document(world, sim.transports(), name="mscms1-probe-cal", endpoint=endpoint)
    doc = copy.deepcopy(truth_doc)
    rng = np.random.default_rng(seed + 1000)
    for s in doc["sensor"]:
        if s["id"] not in HELD:
            s["position"] = [
                float(v + d) for v, d in zip(s["position"], rng.uniform(-PERTURB_M, PERTURB_M, 3), strict=True)
            ]
    return doc, CalRunner(sim, world, truth_doc, plan_out, truth_out), sim.transports()
