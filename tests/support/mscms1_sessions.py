"""Book §5.5.4 sessions in simulated time, through the Cricket driver's own byte handling: the
world of sims.mscms1_book makes each listener's format-3 lines, `CricketDriver.handle_bytes`
turns them into lvm.obs/1 observations (no pty, no wall clock: the 20 sessions of the procedure
comparison take seconds, not hours)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.cricket import CricketDriver, LineFramer
from lvmd.calibration.plan import Plan, parse_plan
from lvmd.site import Site, parse_site
from sims.mscms1_book import book_world, plan_document, site_document
from tests.support.links import RecordingLink

T0_NS = 1_800_000_000_000_000_000


@dataclass
class Session:
    site: Site
    plan: Plan
    observations: list
    truth: dict[str, np.ndarray]  # beacon → true position
    world: object


def session(
    n: int,
    seed: int,
    method: str = "mscms1-free",
    planar: bool = True,
    clean: bool = False,
    hold_s: float = 30.0,
    datum: str = "free",
    perturb_m: float = 0.05,
    pose_error_m: float = 0.0,
) -> Session:
    """One simulated session of topology n; every beacon estimated (datum free) unless `datum`
    is fixed (then three held). The plan's station poses are the truth plus `pose_error_m`
    (uniform), as procedure 1's laser-tracker grid would give them."""
    world = book_world(n, seed, planar=planar, clean=clean, hold_s=hold_s, move_s=5.0)
    transports = {lst.device_id: f"/dev/null-{lst.device_id}" for lst in world.listeners}
    held = () if datum == "free" else tuple(b.sensor_id for b in world.beacons[:3])
    doc = site_document(world, transports, perturb_m=perturb_m, held=held, seed=seed)
    site = parse_site(doc, "<session>")
    plan = parse_plan(
        plan_document(world, T0_NS, method=method, datum=datum, held=held, pose_error_m=pose_error_m, seed=seed),
        "<plan>",
    )
    drivers, framers, links = {}, {}, {}
    for lst in world.listeners:
        links[lst.device_id] = RecordingLink()
        drivers[lst.device_id] = CricketDriver(site.devices[lst.device_id], site, links[lst.device_id])
        framers[lst.device_id] = LineFramer()
    for line in world.advance(world.motion.duration_s):
        drivers[line.listener].handle_bytes(line.line, framers[line.listener], T0_NS + int(line.t * 1e9))
    obs = [o for link in links.values() for o in link.obs]
    return Session(site, plan, obs, {b.sensor_id: b.position.copy() for b in world.beacons}, world)
