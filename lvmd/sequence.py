"""Sequence numbers per stream: stamped by the publisher, checked by every subscriber (issue 7).

`seq` of `lvm.obs/1` (DESIGN.md §5) counts the observations one publishing process has put for one
stream, from 1. A stream is a (sensor, target) pair, written `sensor:target` (`sensor` alone when
the target is null): the observations of one sensor on one target come from one device, while
one sensor's key can carry several devices' streams (every Cricket listener hears beacon us-01).
Zenoh delivers one publisher's samples in order, so a subscriber that sees a stream's seq jump
forward lost samples (a router restart, a congested link, a subscriber that fell behind), and one
that sees it go back saw the publisher restart.
Drivers number their own messages; the link that publishes re-stamps them per stream, because a
driver can serve several sensors (a CAN bus of rotary-laser nodes, a camera's four blobs) and
restarts with its device.
"""

from __future__ import annotations

import itertools
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

#: At most one `seq_gap` report per stream per this many seconds (the rest are added up in it).
REPORT_PERIOD_S = 1.0


def stream_of(obs) -> str:
    """The stream an observation belongs to: `sensor:target`, or `sensor` for a null target."""
    return stream_name(obs.sensor, obs.target)


def stream_name(sensor: str, target: str | None) -> str:
    """`stream_of` from the two ids."""
    return sensor if target is None else f"{sensor}:{target}"


class SeqStamper:
    """The publisher's side: the next seq of an observation's stream."""

    def __init__(self) -> None:
        self._next: dict[tuple[str, str | None], itertools.count] = {}

    def stamp(self, obs) -> None:
        key = (obs.sensor, obs.target)
        counter = self._next.get(key)
        if counter is None:
            counter = self._next[key] = itertools.count(1)
        obs.seq = next(counter)


@dataclass
class SensorSeq:
    last: int
    received: int = 1
    missing: int = 0
    resets: int = 0
    duplicates: int = 0
    unreported: int = 0
    reported_at: float = -1e9


class GapTracker:
    """The subscriber's side: per stream, samples received, missing (gaps), publisher restarts and
    duplicates; `report(event, fields)` is called for each gap (rate-limited per stream) and restart.
    The `sensor` of a report names the stream (`sensor:target`)."""

    def __init__(
        self, report: Callable[[str, dict[str, Any]], None] | None = None, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.sensors: dict[str, SensorSeq] = {}
        self.report = report
        self.clock = clock
        self.totals: Counter[str] = Counter()

    def see(self, sensor: str, seq: int) -> int:
        """Account one sample; returns the number of samples found missing just before it."""
        s = self.sensors.get(sensor)
        if s is None:
            self.sensors[sensor] = SensorSeq(last=seq)
            return 0
        s.received += 1
        if seq == s.last + 1:
            s.last = seq
            self._maybe_report(sensor, s)
            return 0
        if seq > s.last + 1:
            gap = seq - s.last - 1
            s.missing += gap
            s.unreported += gap
            self.totals["missing"] += gap
            first_missing = s.last + 1
            s.last = seq
            self._maybe_report(sensor, s, first_missing=first_missing, last_missing=seq - 1)
            return gap
        if seq == s.last:
            s.duplicates += 1
            self.totals["duplicates"] += 1
            return 0
        # backwards: the publishing process restarted (its count starts at 1 again)
        s.resets += 1
        self.totals["resets"] += 1
        previous, s.last = s.last, seq
        if self.report is not None:
            self.report(
                "seq_reset",
                {
                    "sensor": sensor,
                    "previous": previous,
                    "seq": seq,
                    "error": f"sensor {sensor}: seq went back from {previous} to {seq} (its publisher restarted)",
                },
            )
        return 0

    def see_run(self, sensor: str, first: int, count: int) -> int:
        """Account `count` samples with seq first, first + 1, …: what `count` calls of `see` at
        one instant do (a batch of one stream), in one; returns the samples missing before `first`."""
        missing = self.see(sensor, first)
        if count > 1:
            s = self.sensors[sensor]
            s.received += 1
            s.last = first + 1
            self._maybe_report(sensor, s)  # as `see(first + 1)`; the rest of the run reports nothing more
            s.received += count - 2
            s.last = first + count - 1
        return missing

    def see_all(self, samples: Iterable[tuple[str, int]]) -> None:
        """Account (stream, seq) samples in order, as `see` does each; the runs of one stream's
        consecutive seqs (a device read in a batch) go through `see_run`."""
        run_stream, run_first, run_n = "", 0, 0
        for stream, seq in samples:
            if run_n and stream == run_stream and seq == run_first + run_n:
                run_n += 1
                continue
            if run_n:
                self.see_run(run_stream, run_first, run_n)
            run_stream, run_first, run_n = stream, seq, 1
        if run_n:
            self.see_run(run_stream, run_first, run_n)

    def _maybe_report(self, sensor: str, s: SensorSeq, **where: int) -> None:
        if not s.unreported or self.report is None:
            return
        now = self.clock()
        if now - s.reported_at < REPORT_PERIOD_S:
            return
        s.reported_at = now
        n, s.unreported = s.unreported, 0
        self.report(
            "seq_gap",
            {
                "sensor": sensor,
                "missing": n,
                "missing_total": s.missing,
                "received_total": s.received,
                **where,
                "error": f"sensor {sensor}: {n} observation(s) missing on the bus",
            },
        )

    def flush(self) -> None:
        """Report gaps still held back by the rate limit (at shutdown, at a status period)."""
        for sensor, s in self.sensors.items():
            if s.unreported and self.report is not None:
                s.reported_at = -1e9
                self._maybe_report(sensor, s)

    def summary(self) -> dict[str, dict[str, int]]:
        return {
            k: {
                "received": s.received,
                "missing": s.missing,
                "resets": s.resets,
                "duplicates": s.duplicates,
                "last": s.last,
            }
            for k, s in sorted(self.sensors.items())
        }
