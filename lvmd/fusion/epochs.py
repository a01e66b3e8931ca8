"""Epoch building (DESIGN.md §9): observations of one target within the window of the epoch's
first observation form one epoch. The two targets of a probe share one epoch, so the tip is
computed from A and B measured over the same interval (book §3.1.2)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

from lvmd.model import Observation
from lvmd.site import Site

#: Epoch group of observations without a target (camera blobs to be matched).
UNLABELLED = "(unlabelled)"


@dataclass
class Epoch:
    group: str  # probe id, or the target id for a lone target
    targets: tuple[str, ...]  # targets solved in this epoch
    t_first_ns: int
    observations: list[Observation] = field(default_factory=list)
    seq: int = 0  # order of creation, to keep output in input order


class EpochBuilder:
    """Groups a stream of observations into epochs; `add` returns the epochs it closed.

    An observation joins the open epoch of its group whose first observation is within the window
    of it, else it opens a new one; so observations that arrive late (a slow driver, a longer
    transport) still land in their epoch. An epoch is closed when an observation of its group
    arrives more than two windows after the epoch's start (nothing of that epoch can still come
    in input order), or by `flush`."""

    def __init__(
        self,
        site: Site,
        window_s: float | None = None,
        probes: bool = True,
        counter: itertools.count[int] | None = None,
    ) -> None:
        self.site = site
        self.probes = probes  # False: every target alone (tracked targets; the tracker makes the tip)
        self.window_ns = round((window_s if window_s is not None else site.epoch_window_s) * 1e9)
        self._open: dict[str, list[Epoch]] = {}
        #: per group, the end of the newest window already closed: an observation before it that
        #: joins no open epoch belonged to an epoch that was fused (`is_late`)
        self._closed_until: dict[str, int] = {}
        self._seq = counter if counter is not None else itertools.count()  # shared: one creation order

    def group_of(self, target: str | None) -> tuple[str, tuple[str, ...]]:
        if target is None:  # unlabelled camera blobs: matched by epipolar geometry at fusion
            return UNLABELLED, ()
        probe = self.site.probe_of(target) if self.probes else None
        if probe is not None:
            return probe.id, probe.targets
        body = self.site.body_of(target) if self.site.bodies else None
        if body is not None:
            return body.id, tuple(body.targets)
        return target, (target,)

    def _group(self, obs: Observation) -> tuple[str, tuple[str, ...]]:
        if obs.kind == "tilt" and self.site.bodies:
            body = self.site.body_of_tilt(obs.sensor)
            if body is not None:
                return body.id, tuple(body.targets)
        return self.group_of(obs.target)

    def add(self, obs: Observation) -> list[Epoch]:
        """Place `obs`; returns the epochs of its group that can no longer grow."""
        group, targets = self._group(obs)
        eps = self._open.setdefault(group, [])
        for ep in eps:
            if abs(obs.t_ns - ep.t_first_ns) <= self.window_ns:
                ep.observations.append(obs)
                break
        else:
            eps.append(Epoch(group, targets, obs.t_ns, [obs], seq=next(self._seq)))
        done = [e for e in eps if obs.t_ns - e.t_first_ns > 2 * self.window_ns]
        if done:
            self._open[group] = [e for e in eps if obs.t_ns - e.t_first_ns <= 2 * self.window_ns]
            self._closed(group, done)
        return done

    def _closed(self, group: str, done: list[Epoch]) -> None:
        end = max(e.t_first_ns for e in done) + self.window_ns
        self._closed_until[group] = max(self._closed_until.get(group, end), end)

    def would_join(self, obs: Observation) -> bool:
        """True when an open epoch of the observation's group would take it."""
        group, _ = self._group(obs)
        return any(abs(obs.t_ns - e.t_first_ns) <= self.window_ns for e in self._open.get(group, []))

    def is_late(self, obs: Observation) -> bool:
        """True when the epoch `obs` belongs to was fused already: it joins no open epoch and its
        time is before the end of its group's newest closed window. Judged on the observations'
        own times, not the wall clock, so a fusion loop draining a backlog still opens new epochs
        (a wall-clock rule dropped the first observation of every epoch then, hence all of them)."""
        group, _ = self._group(obs)
        return obs.t_ns <= self._closed_until.get(group, -1) and not self.would_join(obs)

    def oldest_open_seq(self) -> int | None:
        """Creation order of the oldest epoch still open (None when none is)."""
        return min((e.seq for eps in self._open.values() for e in eps), default=None)

    def flush(self, now_ns: int | None = None) -> list[Epoch]:
        """Close epochs whose window ended before `now_ns` (all of them when None), oldest first."""
        out = []
        for group, eps in list(self._open.items()):
            done = [e for e in eps if now_ns is None or now_ns - e.t_first_ns > self.window_ns]
            if done:
                self._open[group] = [e for e in eps if not (now_ns is None or now_ns - e.t_first_ns > self.window_ns)]
                self._closed(group, done)
                out += done
        return sorted(out, key=lambda e: e.seq)
