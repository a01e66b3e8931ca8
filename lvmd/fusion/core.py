"""Observations in, points out: the one fusion path of the live loop, `lvmd fuse` and
`lvmd replay`, with no clock of its own (time is the observations' `t_ns`, or the caller's).

Per target, `[fusion]` of the site chooses the mode (DESIGN.md §11):
- "epoch": each epoch fused as it closes (cooperative or competitive GLS, diagnostics chain);
- "static": the epoch points averaged over `static_period_s` with a stillness test
  (`lvmd.fusion.static`);
- "dynamic": a track per target (`lvmd.fusion.tracking`), started from the first accepted epoch
  and then updated by every observation at its own time; a probe's tip comes from its two tracks.
A probe's tip follows the mode of the probe's first target.
"""

from __future__ import annotations

import itertools

from lvmd.fusion.engine import FuseReport, fuse_epochs
from lvmd.fusion.epochs import Epoch, EpochBuilder
from lvmd.fusion.static import StaticAverager
from lvmd.fusion.tracking import Tracker
from lvmd.model import FusedPoint, Observation
from lvmd.site import Site


class FusionCore:
    def __init__(self, site: Site, method: str = "cooperative", window_s: float | None = None) -> None:
        self.site = site
        self.method = method
        seq = itertools.count()
        self.builder = EpochBuilder(site, window_s, counter=seq)
        self.solo = EpochBuilder(site, window_s, probes=False, counter=seq)  # dynamic targets, untracked yet
        self.static = StaticAverager(site)
        self.tracker = Tracker(site)
        self._tips = {p.tip: p.targets[0] for p in site.probes.values()}

    def mode_of(self, target: str | None) -> str:
        return self.site.fusion.mode_of(self._tips.get(target, target) if target is not None else None)

    def add(self, obs: Observation) -> tuple[list[Epoch], list[FusedPoint]]:
        """Place one observation: returns the epochs it closed (fuse them with `fuse`, batched)
        and the tracked points it produced now."""
        if self.mode_of(obs.target) == "dynamic":
            if self.tracker.has_track(obs.target):
                return [], self.tracker.update(obs)
            # until its track starts a dynamic target's epochs are fused at once (not batched):
            # the first accepted one starts the track
            return [], [p for rep in self.fuse(self.solo.add(obs)) for p in rep.points]
        return self.builder.add(obs), []

    def would_join(self, obs: Observation) -> bool:
        if self.mode_of(obs.target) == "dynamic":
            return self.tracker.has_track(obs.target) or self.solo.would_join(obs)
        return self.builder.would_join(obs)

    def oldest_open_seq(self) -> int | None:
        seqs = [s for s in (self.builder.oldest_open_seq(), self.solo.oldest_open_seq()) if s is not None]
        return min(seqs) if seqs else None

    def fuse(self, epochs: list[Epoch]) -> list[FuseReport]:
        """Fuse closed epochs in one batched solve, then apply each target's mode."""
        reports = fuse_epochs(self.site, epochs, self.method)
        for rep in reports:
            out: list[FusedPoint] = []
            for p in rep.points:
                mode = self.mode_of(p.target)
                if mode == "static":
                    out += self.static.add(p)
                elif mode == "dynamic" and p.target not in self._tips:
                    if not self.tracker.has_track(p.target) and p.verdict == "accepted":
                        self.tracker.start(p)
                    out.append(p)
                elif mode != "dynamic" or not self.tracker.has_track(self._tips[p.target]):
                    out.append(p)
            rep.points = out
        return reports

    def flush(self, now_ns: int | None = None) -> list[Epoch]:
        """Epochs whose window ended before `now_ns` (all when None)."""
        return sorted(self.builder.flush(now_ns) + self.solo.flush(now_ns), key=lambda e: e.seq)

    def flush_static(self, now_ns: int | None = None) -> list[FusedPoint]:
        """Static averages whose period ended before `now_ns` (all when None)."""
        return self.static.flush(now_ns)

    @property
    def window_ns(self) -> int:
        return self.builder.window_ns
