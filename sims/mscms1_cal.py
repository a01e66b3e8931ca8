"""Scenario `mscms1-cal`: book §5.5.4's MScMS-I calibration session through the real Cricket
protocol — a topology of `nodes` beacons (8, 16, 20 or 24) at random over the 30 m² ceiling, off
like an installation drawing's (±50 mm); the 700 mm artefact's five listeners, each a pty; the
artefact held at 7 placements on the floor grid for `hold_s` each (the book: 30 s at 1 Hz).

`--plan-out` gets the plan (method mscms1-planar, datum free, every beacon estimated; each
station's window 1 s inside its hold and its pose as procedure 1's laser-tracker grid would give
it, so `lvmd calibrate --method` runs the three procedures on the same data, as the book did);
`--truth-out` the truth (every beacon's true position and every placement's pose). Both are
written when the simulation starts: the windows are wall-clock times."""

from __future__ import annotations

import time

from sims.cricket import CricketRunner, CricketSimulator
from sims.mscms1_book import ArtefactMotion, book_world, plan_document, site_document
from sims.session_files import write_session_files

MOVE_S = 3.0
LEAD_S = 3.0  # the daemon's drivers open their ptys and read `G CF` before the first hold


class BookCalRunner(CricketRunner):
    """Runs the simulation and, as it starts, writes the plan and the truth."""

    def __init__(self, sim, world, plan_out: str | None, truth_out: str | None, method: str) -> None:
        super().__init__(sim, world)
        self.plan_out, self.truth_out, self.method = plan_out, truth_out, method

    def run(self, stop, duration_s=None, site="mscms1-cal") -> None:
        t0_ns = time.time_ns()
        plan = plan_document(self.world, t0_ns, method=self.method, datum="free")
        truth = {
            "site": {"name": site},
            "sensor": [{"id": b.sensor_id, "position": [float(v) for v in b.position]} for b in self.world.beacons],
            "station": [
                {"id": f"s{k + 1}", "pose": [float(v) for v in p]} for k, p in enumerate(self.world.motion.poses)
            ],
        }
        write_session_files("mscms1-cal", self.plan_out, plan, self.truth_out, truth)
        self.sim.run(stop, duration_s=duration_s or self.world.motion.duration_s, site=site, t0_ns=t0_ns)


def build(
    directory: str,
    endpoint: str,
    seed: int,
    clean: bool,
    plan_out: str | None,
    truth_out: str | None,
    nodes: int = 16,
    hold_s: float = 30.0,
    planar: bool = True,
):
    """(site document with drawing-like beacon positions, runner, transports)."""
    world = book_world(nodes, seed, planar=planar, clean=clean, hold_s=hold_s, move_s=MOVE_S)
    motion = world.motion
    assert isinstance(motion, ArtefactMotion)
    motion.lead_s = LEAD_S
    sim = CricketSimulator(world, directory)
    doc = site_document(world, sim.transports(), endpoint=endpoint, seed=seed)
    return doc, BookCalRunner(sim, world, plan_out, truth_out, "mscms1-planar"), sim.transports()
