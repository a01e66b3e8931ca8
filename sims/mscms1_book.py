"""The MScMS-I calibration tests of book §5.5.4, as a world: N Cricket beacons at random over a
30 m² ceiling (6 × 5 m at 3 m: the ≈ 90 m³ volume; the four topologies N = 8, 16, 20, 24), facing
down; the artefact, five Cricket listeners on the corners and the centre of a 700 mm square
(§5.5.4's geometry: the digest's flag on Fig. 5.7), facing up; 7 placements on a ≈ 1.5 m grid
over the floor, held `hold_s` each (the book: 30 s at 1 Hz) and moved in `move_s` between.

`planar`: every placement lies on the floor, level (procedure 3's assumption); otherwise each
placement is raised by up to `rough_m` and tilted by up to `rough_deg` (a support that breaks it).

Knows geometry and physics (sims.cricket's ranging model), never a driver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lvmd.geometry import rotation
from sims.cricket import CricketErrorModel, CricketWorld, Listener
from sims.world import Beacon

ROOM = (6.0, 5.0)
CEILING_M = 3.0
TOPOLOGIES = (8, 16, 20, 24)
HALF = 0.35
ARTEFACT = {
    "R0": (0.0, 0.0, 0.0),
    "R1": (-HALF, -HALF, 0.0),
    "R2": (HALF, -HALF, 0.0),
    "R3": (HALF, HALF, 0.0),
    "R4": (-HALF, HALF, 0.0),
}
#: 7 placements on a 1.5 m grid, staggered rows (the book: "7 positions covered the working area")
STATION_XY = ((1.5, 1.0), (3.0, 1.0), (4.5, 1.0), (2.25, 2.5), (3.75, 2.5), (1.5, 4.0), (4.5, 4.0))


def topology(n: int, seed: int, min_spacing: float = 0.4) -> list[Beacon]:
    """n beacons uniformly at random over the ceiling, no two closer than `min_spacing`."""
    rng = np.random.default_rng(seed)
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = np.array([rng.uniform(0.2, ROOM[0] - 0.2), rng.uniform(0.2, ROOM[1] - 0.2)])
        if all(np.linalg.norm(p - q) >= min_spacing for q in pts):
            pts.append(p)
    return [
        Beacon(
            f"us-{k + 1:02d}",
            f"1:{0x30 + k:x}:3c:{0x11 + 5 * k:x}:a:0:0:{0x40 + 3 * k:x}",
            np.array([p[0], p[1], CEILING_M]),
            (math.pi, 0.0, 0.0),
            np.array([0.0, 0.0, -1.0]),
        )
        for k, p in enumerate(pts)
    ]


def placements(seed: int, planar: bool = True, rough_m: float = 0.15, rough_deg: float = 5.0) -> list[np.ndarray]:
    """The 7 artefact poses (x, y, z, ω, φ, κ): on the grid, turned at random about the vertical;
    level on z = 0 if `planar`, else raised and tilted at random."""
    rng = np.random.default_rng(seed + 77)
    out = []
    for x, y in STATION_XY:
        dx, dy = rng.uniform(-0.1, 0.1, 2)
        kappa = rng.uniform(-math.pi, math.pi)
        z, om, ph = 0.0, 0.0, 0.0
        if not planar:
            z = rng.uniform(0.0, rough_m)
            om, ph = np.radians(rng.uniform(-rough_deg, rough_deg, 2))
        out.append(np.array([x + dx, y + dy, z, om, ph, kappa]))
    return out


@dataclass
class ArtefactPose:
    points: dict[str, np.ndarray]
    axis: np.ndarray  # the listeners' face: the artefact's +z
    moving: bool


@dataclass
class ArtefactMotion:
    """Hold each placement `hold_s`, move to the next in `move_s` (straight, angles linear)."""

    poses: list[np.ndarray]
    hold_s: float = 30.0
    move_s: float = 30.0
    lead_s: float = 2.0  # before the first hold: the devices come up
    _legs: list = field(default_factory=list, repr=False)

    def windows(self) -> list[tuple[float, float]]:
        """(start, end) of every hold, s from the start."""
        return [
            (self.lead_s + k * (self.hold_s + self.move_s), self.lead_s + k * (self.hold_s + self.move_s) + self.hold_s)
            for k in range(len(self.poses))
        ]

    @property
    def duration_s(self) -> float:
        return self.windows()[-1][1] + 1.0

    def pose(self, t: float) -> ArtefactPose:
        period = self.hold_s + self.move_s
        k = int(max(t - self.lead_s, 0.0) // period)
        into = max(t - self.lead_s, 0.0) - k * period
        if k >= len(self.poses) - 1 or into <= self.hold_s:
            p, moving = self.poses[min(k, len(self.poses) - 1)], False
        else:
            f = (into - self.hold_s) / self.move_s
            p, moving = self.poses[k] + f * (self.poses[k + 1] - self.poses[k]), True
        R = rotation(*p[3:])
        return ArtefactPose({lab: R @ np.array(v) + p[:3] for lab, v in ARTEFACT.items()}, R[:, 2], moving)


class ArtefactWorld(CricketWorld):
    """CricketWorld whose listeners sit on the artefact's devices."""

    def _listener_pos(self, pose, target: str) -> np.ndarray:
        return pose.points[target]


def book_world(
    n: int, seed: int, planar: bool = True, clean: bool = False, hold_s: float = 30.0, move_s: float = 30.0
) -> ArtefactWorld:
    """The §5.5.4 test world for topology n (module docstring). `clean`: no late-cycle errors and
    no reflections (collisions stay)."""
    model = CricketErrorModel(interval_s=(0.75, 1.25))  # §5.5.4: "working frequency was 1 Hz"
    if clean:
        model.late_cycle = model.reflections = False
    listeners = [
        Listener(f"cricket-{lab}", lab, f"1:c8:6a:{0xB0 + i:x}:a:0:0:{0xD0 + i:x}", 1800.0 + 97 * i)
        for i, lab in enumerate(ARTEFACT)
    ]
    motion = ArtefactMotion(placements(seed, planar), hold_s=hold_s, move_s=move_s)
    return ArtefactWorld(topology(n, seed), listeners, motion, model, seed=seed)  # type: ignore[arg-type]


def site_document(
    world: ArtefactWorld,
    transports: dict[str, str],
    endpoint: str = "tcp/127.0.0.1:7447",
    perturb_m: float = 0.05,
    held: tuple[str, ...] = (),
    seed: int = 0,
    name: str = "mscms1-cal",
) -> dict:
    """The site file of this world with every beacon not `held` off by up to ±perturb_m per axis
    (uniform: an installation drawing's)."""
    from sims.cricket import site_document as cricket_site

    doc = cricket_site(world, transports, name=name, endpoint=endpoint)
    rng = np.random.default_rng(seed + 1000)
    for s in doc["sensor"]:
        if s["id"] not in held:
            s["position"] = [
                float(v + d) for v, d in zip(s["position"], rng.uniform(-perturb_m, perturb_m, 3), strict=True)
            ]
    return doc


def plan_document(
    world: ArtefactWorld,
    t0_ns: int,
    method: str = "mscms1-free",
    datum: str = "free",
    held: tuple[str, ...] = (),
    pose_error_m: float = 0.0,
    seed: int = 0,
    margin_s: float = 1.0,
) -> dict:
    """The calibration plan: the artefact as the body, one station per hold (its window `margin_s`
    inside it, so that no sample of the move counts), each with its pose as procedure 1's
    laser-tracker grid gives it: the truth plus up to ±pose_error_m per axis (uniform)."""
    rng = np.random.default_rng(seed + 2000)
    m: ArtefactMotion = world.motion  # type: ignore[assignment]
    margin = min(margin_s, 0.2 * m.hold_s)
    stations = []
    for k, ((a, b), pose) in enumerate(zip(m.windows(), m.poses, strict=True)):
        known = pose.copy()
        known[:3] += rng.uniform(-pose_error_m, pose_error_m, 3)
        stations.append(
            {
                "id": f"s{k + 1}",
                "body": "artefact",
                "t_start_ns": t0_ns + int((a + margin) * 1e9),
                "t_end_ns": t0_ns + int((b - margin) * 1e9),
                "pose": [float(v) for v in known],
            }
        )
    return {
        "calibration": {
            "method": method,
            "id": f"mscms1-cal-{len(world.beacons)}",
            "estimate": [b.sensor_id for b in world.beacons if b.sensor_id not in held],
            "datum": datum,
            "body": [{"id": "artefact", "targets": {k: list(v) for k, v in ARTEFACT.items()}, "sigma": 5e-6}],
            "station": stations,
        }
    }
