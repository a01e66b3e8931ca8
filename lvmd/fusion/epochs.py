"""Epoch building (DESIGN.md §9): observations of one target within the window of the epoch's
first observation form one epoch. The two targets of a probe share one epoch, so the tip is
computed from A and B measured over the same interval (book §3.1.2)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lvmd.model import Observation
from lvmd.site import Site

#: Epoch group of observations without a target (camera blobs to be matched).
UNLABELLED = "(unlabelled)"


@dataclass
class Epoch:
    group: str                  # probe id, or the target id for a lone target
    targets: tuple[str, ...]    # targets solved in this epoch
    t_first_ns: int
    observations: list[Observation] = field(default_factory=list)
    seq: int = 0                # order of creation, to keep output in input order


class EpochBuilder:
    """Groups a stream of observations into epochs; `add` returns the epochs it closed."""

    def __init__(self, site: Site, window_s: float | None = None) -> None:
        self.site = site
        self.window_ns = int(round((window_s if window_s is not None else site.epoch_window_s) * 1e9))
        self._open: dict[str, Epoch] = {}
        self._count = 0

    def group_of(self, target: str | None) -> tuple[str, tuple[str, ...]]:
        if target is None:  # unlabelled camera blobs: matched by epipolar geometry at fusion
            return UNLABELLED, ()
        probe = self.site.probe_of(target)
        if probe is not None:
            return probe.id, probe.targets
        return target, (target,)

    def add(self, obs: Observation) -> list[Epoch]:
        """Place `obs`; an observation past its group's window closes that epoch first."""
        group, targets = self.group_of(obs.target)
        closed: list[Epoch] = []
        ep = self._open.get(group)
        if ep is not None and abs(obs.t_ns - ep.t_first_ns) > self.window_ns:
            closed.append(self._open.pop(group))
            ep = None
        if ep is None:
            ep = Epoch(group, targets, obs.t_ns, seq=self._count)
            self._count += 1
            self._open[group] = ep
        ep.observations.append(obs)
        return closed

    def oldest_open_seq(self) -> int | None:
        """Creation order of the oldest epoch still open (None when none is)."""
        return min((e.seq for e in self._open.values()), default=None)

    def flush(self, now_ns: int | None = None) -> list[Epoch]:
        """Close epochs whose window ended before `now_ns` (all of them when None), oldest first."""
        out = [e for e in self._open.values() if now_ns is None or now_ns - e.t_first_ns > self.window_ns]
        for e in out:
            del self._open[e.group]
        return sorted(out, key=lambda e: e.seq)
