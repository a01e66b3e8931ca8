"""Observations in, points out: the one fusion path of the live loop, `lvmd fuse` and
`lvmd replay`, with no clock of its own (time is the observations' `t_ns`, or the caller's).

Per target, `[fusion]` of the site chooses the mode (DESIGN.md §11; lvmd.fusion.modes):
- "epoch": each epoch fused as it closes (cooperative or competitive GLS, diagnostics chain);
- "static": the epoch points averaged over `static_period_s` with a stillness test;
- "dynamic": a track per target, started from the first accepted epoch and then updated by
  every observation at its own time; a probe's tip comes from its two tracks.
A probe's tip follows the mode of the probe's first target.

The interface is four calls: `add` an admitted observation (lvmd.fusion.admission), `fuse` the
epochs it closed (batched), `flush_epochs` by the clock, `flush_modes` for what the modes complete.
"""

from __future__ import annotations

import itertools

from lvmd.fusion.engine import FuseReport, fuse_epochs
from lvmd.fusion.epochs import Epoch, EpochBuilder
from lvmd.fusion.modes import DynamicMode, EpochMode, StaticMode, TargetMode
from lvmd.fusion.tracking import Tracker
from lvmd.model import FusedPoint, Observation
from lvmd.site import Site


class FusionCore:
    def __init__(self, site: Site, method: str = "cooperative", window_s: float | None = None) -> None:
        self.site = site
        self.method = method
        seq = itertools.count()
        self.builder = EpochBuilder(site, window_s, counter=seq)
        # targets fused at once (dynamic, untracked yet): epochs of their own
        self.solo = EpochBuilder(site, window_s, probes=False, counter=seq)
        self._tips = {p.tip: p.targets[0] for p in site.probes.values()}
        self.dynamic = DynamicMode(site, self._tips)
        self.modes: dict[str, TargetMode] = {"epoch": EpochMode(), "static": StaticMode(site), "dynamic": self.dynamic}

    @property
    def tracker(self) -> Tracker:
        return self.dynamic.tracker

    def mode_for(self, target: str | None) -> TargetMode:
        """The target's mode from `[fusion]`; a tip follows its probe's first target."""
        name = self.site.fusion.mode_of(self._tips.get(target, target) if target is not None else None)
        return self.modes[name]

    def add(self, obs: Observation) -> tuple[list[Epoch], list[FusedPoint]]:
        """Place one admitted observation: returns the epochs it closed (fuse them with `fuse`,
        batched) and the points made from it now (a track's update, an epoch fused at once)."""
        mode = self.mode_for(obs.target)
        made = mode.observe(obs)
        if made is not None:
            return [], made
        if mode.fuse_at_once:
            closed = self.solo.add(obs)
            return [], [p for rep in self.fuse(closed) for p in rep.points] if closed else []
        return self.builder.add(obs), []

    def is_late(self, obs: Observation) -> bool:
        """Whether `obs` has no place left: its epoch was fused (lvmd.fusion.epochs `is_late`) and
        no track takes it. (A track judges lateness itself: `dynamic_history_s`.)"""
        if self.mode_for(obs.target) is self.dynamic:
            return not self.tracker.has_track(obs.target) and self.solo.is_late(obs)
        return self.builder.is_late(obs)

    def oldest_open_seq(self) -> int | None:
        seqs = [s for s in (self.builder.oldest_open_seq(), self.solo.oldest_open_seq()) if s is not None]
        return min(seqs) if seqs else None

    def fuse(self, epochs: list[Epoch]) -> list[FuseReport]:
        """Fuse closed epochs in one batched solve, then hand each point to its target's mode."""
        reports = fuse_epochs(self.site, epochs, self.method)
        for rep in reports:
            rep.points = [q for p in rep.points for q in self.mode_for(p.target).epoch_point(p)]
        return reports

    def flush_epochs(self, now_ns: int | None = None) -> list[Epoch]:
        """Epochs whose window ended before `now_ns` (all when None)."""
        return sorted(self.builder.flush(now_ns) + self.solo.flush(now_ns), key=lambda e: e.seq)

    def flush_modes(self, now_ns: int | None = None) -> list[FusedPoint]:
        """Points the modes complete by `now_ns` (static averages; all they hold when None)."""
        return [p for mode in self.modes.values() for p in mode.flush(now_ns)]

    @property
    def window_ns(self) -> int:
        return self.builder.window_ns
