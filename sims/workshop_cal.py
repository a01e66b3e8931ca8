"""Scenario `workshop-cal`: seed 003 §4's acquisition in the workshop (sims/workshop.py), through
every family's real protocol — the probe's tip V set on the four seats (A–D, a 400 mm square) of
a plate of known geometry placed at three locations c1–c3 on 0.9 m tables: twelve acquisitions,
held `HOLD_S` each, the probe's axis tilted 3–12°, its inclinometer (incl-1) on board.

The site file's poses are off like an installation drawing's (±50 mm, ±2°, uniform) except the
GeoCOM laser tracker lt-1's, which defines the frame (datum fixed). Sensors that see the probe
at fewer than `MIN_STATIONS` acquisitions (by the simulators' own visibility: camera field of view
and marker range, the Cricket cones, both fans of a rotary laser) cannot be calibrated from this
session: they keep their true pose and are held too (the sim says which).

`--plan-out`: method network, the probe as a body (A, B on its axis, the tip its origin, tilt
incl-1), the twelve stations, and the plate's six seat-to-seat distances per location as
`[[calibration.length]]` (seed 003 eqs. 30–31; σ 10 µm). `--truth-out`: every sensor's true pose
and every station's true tip and axis."""

from __future__ import annotations

import copy
import math
import time

import numpy as np

from sims.session_files import write_session_files
from sims.workshop import build as build_workshop
from sims.world import ProbeMotion

HOLD_S = 6.0
MARGIN_S = 2.0  # the window the middle 2 s: a loaded host stamps observations up to ~2 s late
PERTURB_M, PERTURB_RAD = 0.05, math.radians(2.0)
HELD = ("lt-1",)
MIN_STATIONS = 3
SEATS = {"A": (-0.2, -0.2), "B": (0.2, -0.2), "C": (0.2, 0.2), "D": (-0.2, 0.2)}
PLATE_AT = {"c1": (2.0, 1.8, 0.9), "c2": (4.0, 1.9, 0.9), "c3": (3.0, 3.3, 0.9)}
SEAT_SIGMA_M = 1e-5


def tips() -> list[tuple[str, np.ndarray]]:
    """(location+seat, tip position) of the twelve acquisitions, in order."""
    return [
        (f"{c}{seat}", np.array([x + dx, y + dy, z]))
        for c, (x, y, z) in PLATE_AT.items()
        for seat, (dx, dy) in SEATS.items()
    ]


class PlateMotion(ProbeMotion):
    """ProbeMotion through the plate's seats (the tip on the seat, the axis tilted at random)."""

    def _random_pose(self, rng, near=None):
        k = getattr(self, "_k", 0)
        self._k = k + 1
        V = tips()[k % 12][1]
        tilt, az = math.radians(rng.uniform(3, self.max_tilt_deg)), rng.uniform(0, 2 * math.pi)
        axis = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
        return V + self.d_AV * axis, axis


def _coverage(b, stations: list[tuple[float, float]]) -> dict[str, int]:
    """Per sensor, at how many acquisitions the simulators let it see the probe's targets."""
    from sims.cricket import CricketSimulator
    from sims.rlat import RlatSimulator

    count: dict[str, int] = {}
    poses = [b.motion.pose(0.5 * (t0 + t1)) for t0, t1 in stations]
    for sim in b.sims:
        if isinstance(sim, CricketSimulator):
            for beacon in sim.world.beacons:
                count[beacon.sensor_id] = sum(
                    any(sim.world.link(beacon, p, pose.axis) for p in (pose.A, pose.B)) for pose in poses
                )
        elif isinstance(sim, RlatSimulator):
            for tx in sim.net.transmitters:
                count[tx.sensor_id] = sum(
                    all(h is not None for h in tx.hit_angles(tx.R.T @ (pose.A - tx.position))) for pose in poses
                )
        elif hasattr(sim, "cam"):
            cam = sim.cam
            sid = next(
                d["sensor"] for d in b.doc["device"] if d["transport"] in (getattr(sim, "url", None), _link(sim))
            )
            seen = 0
            for pose in poses:
                loc = cam.R.T @ (pose.A - cam.position)
                if loc[2] > 0.3 and np.linalg.norm(loc) < 6.0 and bool(cam.model.in_view(cam.model.project(loc))):
                    seen += 1
            count[sid] = seen
    for s in b.doc["sensor"]:
        if s["kind"] == "hybrid":
            count[s["id"]] = len(poses)
    return count


def _link(sim) -> str | None:
    port = getattr(sim, "port", None)
    return getattr(port, "link_path", None)


class WorkshopCalRunner:
    """Writes the plan and the truth as the simulation starts, then runs every simulator."""

    def __init__(self, workshop_runner, motion, plan_doc_of, truth_doc: dict, plan_out, truth_out) -> None:
        self.workshop, self.motion, self.plan_doc_of = workshop_runner, motion, plan_doc_of
        self.truth_doc, self.plan_out, self.truth_out = truth_doc, plan_out, truth_out

    @property
    def bus(self):
        return self.workshop.bus

    @bus.setter
    def bus(self, b) -> None:
        self.workshop.bus = b

    @property
    def stats(self):
        return self.workshop.stats

    def run(self, stop, duration_s=None, site="workshop-cal") -> None:
        t0_ns = time.time_ns()
        write_session_files("workshop-cal", self.plan_out, self.plan_doc_of(t0_ns), self.truth_out, self.truth_doc)
        self.workshop.run(stop, duration_s=duration_s or self.duration_s, site=site)

    @property
    def duration_s(self) -> float:
        return self.motion._legs[-1][0] + 2.0


def _stations(motion: PlateMotion) -> list[tuple[float, float]]:
    """(start, end) s of the twelve holds."""
    motion._build(600.0)
    holds = [(t0, t0 + dur) for t0, A0, _, A1, _, dur in motion._legs if np.array_equal(A0, A1)]
    return holds[:12]


def build(directory: str, endpoint: str, seed: int, clean: bool, plan_out: str | None, truth_out: str | None):
    """(site document with drawing-like poses, runner, transports)."""
    motion = PlateMotion(hold_s=HOLD_S, speed=1.0, seed=seed)
    motion.max_tilt_deg = 12.0
    doc, runner, transports, b = build_workshop(
        directory, endpoint, seed=seed, clean=clean, motion=motion, name="workshop-cal"
    )
    holds = _stations(motion)
    motion._legs = [leg for leg in motion._legs if leg[0] <= holds[-1][1] + 1e-9]
    coverage = _coverage(b, holds)
    unseen = sorted(s for s, n in coverage.items() if n < MIN_STATIONS)
    held = set(HELD) | set(unseen)
    truth_doc = {
        "site": {"name": "workshop-cal"},
        "sensor": [
            {"id": s["id"], "position": list(s["position"]), "rotation": list(s.get("rotation", [0.0, 0.0, 0.0]))}
            for s in doc["sensor"]
            if s["kind"] != "tilt"
        ],
        "station": [
            {"id": f"s{k + 1}", "seat": name, "tip": [float(v) for v in tip]} for k, (name, tip) in enumerate(tips())
        ],
        "held": sorted(held),
        "coverage": coverage,
    }
    truth_site = copy.deepcopy(doc)
    rng = np.random.default_rng(seed + 1000)
    for s in doc["sensor"]:
        if s["kind"] == "tilt" or s["id"] in held:
            continue
        s["position"] = [
            float(v + d) for v, d in zip(s["position"], rng.uniform(-PERTURB_M, PERTURB_M, 3), strict=True)
        ]
        if s["kind"] != "distance":
            s["rotation"] = [
                float(v + d) for v, d in zip(s["rotation"], rng.uniform(-PERTURB_RAD, PERTURB_RAD, 3), strict=True)
            ]
    estimate = [s["id"] for s in truth_site["sensor"] if s["kind"] != "tilt" and s["id"] not in held]

    def plan_doc_of(t0_ns: int) -> dict:
        names = [n for n, _ in tips()]
        stations = [
            {
                "id": f"s{k + 1}",
                "body": "probe",
                "t_start_ns": t0_ns + int((a + MARGIN_S) * 1e9),
                "t_end_ns": t0_ns + int((e - MARGIN_S) * 1e9),
            }
            for k, (a, e) in enumerate(holds)
        ]
        lengths = []
        pos = dict(tips())
        for c in PLATE_AT:
            seats = [f"{c}{s}" for s in SEATS]
            for i, a in enumerate(seats):
                for bb in seats[i + 1 :]:
                    lengths.append(
                        {
                            "a": f"s{names.index(a) + 1}",
                            "b": f"s{names.index(bb) + 1}",
                            "d": float(np.linalg.norm(pos[a] - pos[bb])),
                            "sigma": SEAT_SIGMA_M,
                        }
                    )
        return {
            "calibration": {
                "method": "network",
                "id": "workshop-cal",
                "estimate": estimate,
                "datum": "fixed",
                "body": [
                    {
                        "id": "probe",
                        "targets": {"A": [0.0, 0.0, motion.d_AV], "B": [0.0, 0.0, motion.d_AV - motion.d_AB]},
                        "sigma": 1e-5,
                        "tilt": "incl-1",
                    }
                ],
                "station": stations,
                "length": lengths,
            }
        }

    return doc, WorkshopCalRunner(runner, motion, plan_doc_of, truth_doc, plan_out, truth_out), transports
