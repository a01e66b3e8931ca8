"""The three ways a target is fused (DESIGN.md §11; docs/fusion-modes.md), behind one interface.

Each mode sees a target's observations before the epochs do (`observe`), the points of its
closed epochs (`epoch_point`), and the clock (`flush`). `FusionCore` keeps one of each and asks
the site which one a target uses; callers (the live loop, `lvmd fuse`, replay) see only the core.
"""

from __future__ import annotations

from typing import Protocol

from lvmd.diagnostics.chain import advisory
from lvmd.fusion.static import StaticAverager
from lvmd.fusion.tracking import Tracker, start_covariance
from lvmd.model import FusedPoint, Observation
from lvmd.site import Site


class TargetMode(Protocol):
    #: True: an epoch of this mode's target is fused as soon as it closes, alone (not batched).
    fuse_at_once: bool

    def observe(self, obs: Observation) -> list[FusedPoint] | None:
        """Points made from `obs` by the mode itself, or None: `obs` goes into an epoch."""
        ...

    def epoch_point(self, p: FusedPoint) -> list[FusedPoint]:
        """What comes out for one point of a fused epoch (the point, an average, nothing)."""
        ...

    def flush(self, now_ns: int | None) -> list[FusedPoint]:
        """Points the mode completes by `now_ns` (all it holds when None)."""
        ...


class EpochMode:
    """ "epoch": every epoch's point as it is fused."""

    fuse_at_once = False

    def observe(self, obs: Observation) -> list[FusedPoint] | None:
        return None

    def epoch_point(self, p: FusedPoint) -> list[FusedPoint]:
        return [p]

    def flush(self, now_ns: int | None) -> list[FusedPoint]:
        return []


class StaticMode:
    """ "static": epoch points averaged over `static_period_s` with a stillness test (lvmd.fusion.static)."""

    fuse_at_once = False

    def __init__(self, site: Site) -> None:
        self.averager = StaticAverager(site)

    def observe(self, obs: Observation) -> list[FusedPoint] | None:
        return None

    def epoch_point(self, p: FusedPoint) -> list[FusedPoint]:
        return self.averager.add(p)

    def flush(self, now_ns: int | None) -> list[FusedPoint]:
        return self.averager.flush(now_ns)


class DynamicMode:
    """ "dynamic": a track per target (lvmd.fusion.tracking), started from its first accepted epoch
    point and then updated by every observation at its own time. A probe's tip comes from its two
    tracks; until they run, the tip of each epoch goes out."""

    fuse_at_once = True

    def __init__(self, site: Site, tips: dict[str, str]) -> None:
        self.tracker = Tracker(site)
        #: checks that only warn (lvmd.diagnostics.chain.advisory): they do not stop a start
        self.advisory = advisory(site.diagnostics)
        #: tip id → the probe's first target
        self.tips = tips

    def observe(self, obs: Observation) -> list[FusedPoint] | None:
        return self.tracker.update(obs) if self.tracker.has_track(obs.target) else None

    def epoch_point(self, p: FusedPoint) -> list[FusedPoint]:
        if p.target in self.tips:
            return [] if self.tracker.has_track(self.tips[p.target]) else [p]
        if not self.tracker.has_track(p.target):
            cov = start_covariance(p, self.advisory)
            if cov is not None:
                self.tracker.start(p, cov)
        return [p]

    def flush(self, now_ns: int | None) -> list[FusedPoint]:
        return []
