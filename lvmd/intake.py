"""What the fusion loop lets in from the bus under load (issue 16 §5): bad samples shed before
they cost what a valid one costs, and their reports aggregated.

- `DiagAggregator`: a rejected-input report is published the first time an (event, key) occurs
  in a period (default 1 s) with that first offending sample's error; the rest of the period is
  counted and published once when it ends (`count`, `period_s`, the first error). A flood of a
  million bad samples is two reports a second per key, not a million.
- `Shedder`: runs in the bus's receive thread, before the queue. A sample that cannot be an
  `lvm.obs/1` object (empty, over the size limit, not `{…}`, no schema) is refused there for the
  cost of a few byte comparisons. A key that sent more than `quarantine_bad_per_s` bad samples in
  the last second is quarantined: its samples are admitted at most `quarantine_rate_per_s` (a
  token bucket, above any real sensor's rate), the rest shed and counted, until a second passes
  with fewer bad ones. Other keys, i.e. the valid streams of other sensors, are never touched.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from lvmd.model import MAX_SAMPLE_BYTES, OBS_SCHEMA
from lvmd.obsbatch import BATCH_SCHEMA, MAX_BATCH_BYTES
from lvmd.obsbatch import MAGIC as BATCH_MAGIC
from lvmd.obsnode import MAGIC as NODE_MAGIC
from lvmd.obsnode import MAX_NODE_BYTES
from lvmd.obsnode import SCHEMA as NODE_SCHEMA

#: Bytes that a sample must contain to be worth parsing.
_SCHEMA_BYTES = f'"{OBS_SCHEMA}"'.encode()
_WS = b" \t\r\n"


def cheap_reject(payload: bytes, batch: bool = False, node: bool = False) -> str | None:
    """Why `payload` cannot be an lvm.obs/1 JSON object (with `batch`, an lvm.obsbatch/1 sample;
    with `node`, an lvm.obsnode/1 sample), judged without parsing it (None: parse it)."""
    if not payload:
        return "empty sample"
    if node:
        return _binary_reject(payload, MAX_NODE_BYTES, NODE_MAGIC, NODE_SCHEMA)
    if batch:
        return _binary_reject(payload, MAX_BATCH_BYTES, BATCH_MAGIC, BATCH_SCHEMA)
    if len(payload) > MAX_SAMPLE_BYTES:
        return f"larger than {MAX_SAMPLE_BYTES} bytes"
    body = payload.strip(_WS)
    if body[:1] != b"{":
        return "not a JSON object (an lvm.obs/1 sample starts with '{')"
    if body[-1:] != b"}":
        return "not valid JSON: truncated or unterminated (no closing '}')"
    if _SCHEMA_BYTES not in body:
        return f"no {OBS_SCHEMA!r} schema"
    return None


def _binary_reject(payload: bytes, limit: int, magic: bytes, schema: str) -> str | None:
    if len(payload) > limit:
        return f"larger than {limit} bytes"
    if payload[:4] != magic:
        return f"not an {schema} sample (it starts with {payload[:4]!r}, not {magic!r})"
    return None


@dataclass
class _Tally:
    period_start: float
    count: int = 0  # occurrences after the first in this period
    first: dict = field(default_factory=dict)


class DiagAggregator:
    """Aggregated reports of rejected input; thread-safe (`note` from any thread, `flush` from one).

    `publish(event, fields)` is called from `flush` only, so a caller in a receive thread never
    waits on the bus."""

    def __init__(
        self,
        publish: Callable[[str, dict[str, Any]], None],
        period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.publish = publish
        self.period_s = period_s
        self.clock = clock
        self._lock = threading.Lock()
        self._tallies: dict[tuple[str, str], _Tally] = {}
        self._pending: list[tuple[str, dict[str, Any]]] = []
        #: Reports actually published, by event (the test and the status sample read it).
        self.published = 0

    def note(self, event: str, key: str, **fields: Any) -> None:
        now = self.clock()
        with self._lock:
            t = self._tallies.get((event, key))
            if t is None or now - t.period_start >= self.period_s:
                if t is not None and t.count:
                    self._pending.append((event, self._summary(key, t, now)))
                self._tallies[(event, key)] = _Tally(now, 0, fields)
                self._pending.append((event, {"key": key, **fields}))
            else:
                t.count += 1

    def _summary(self, key: str, t: _Tally, now: float) -> dict[str, Any]:
        return {
            "key": key,
            "count": t.count,
            "period_s": round(now - t.period_start, 3),
            "aggregated": True,
            "first": t.first,
            "error": f"{t.count} more like this in {now - t.period_start:.1f} s",
        }

    def flush(self) -> None:
        """Publish the first reports of new periods and the summaries of ended ones."""
        now = self.clock()
        with self._lock:
            for k, t in list(self._tallies.items()):
                if now - t.period_start >= self.period_s:
                    if t.count:
                        self._pending.append((k[0], self._summary(k[1], t, now)))
                    del self._tallies[k]
            pending, self._pending = self._pending, []
        for event, fields in pending:
            self.publish(event, fields)
            self.published += 1


class Shedder:
    """Per-key admission in the receive thread (see the module docstring); thread-safe counters."""

    def __init__(
        self,
        report: DiagAggregator,
        quarantine_bad_per_s: int = 200,
        quarantine_rate_per_s: float = 2000.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.report = report
        self.limit = quarantine_bad_per_s
        self.rate = quarantine_rate_per_s
        self.clock = clock
        self._lock = threading.Lock()
        self._window: dict[str, list] = {}  # key → [start of its 1-s window, bad samples in it]
        self._hot: dict[str, float] = {}  # key → when it last went over the limit
        self._tokens: dict[str, list] = {}  # quarantined key → [tokens, last refill]
        #: shed_malformed (cheap check), shed_quarantine (over the budget of a quarantined key)
        self.counters: dict[str, int] = {"shed_malformed": 0, "shed_quarantine": 0, "quarantined_keys": 0}

    def admit(self, key: str, payload: bytes) -> bool:
        """True: queue the sample for parsing. False: shed (counted; reported, aggregated)."""
        why = cheap_reject(payload, "/obsbatch/" in key, "/obsnode/" in key)
        if why is not None:
            self.counters["shed_malformed"] += 1
            self.bad(key)
            self.report.note("rejected_input", key, error=f"{key}: {why}", sample=payload[:80].hex())
            return False
        bucket = self._tokens.get(key)
        if bucket is None:
            return True
        now = self.clock()
        with self._lock:
            bucket[0] = min(self.rate, bucket[0] + (now - bucket[1]) * self.rate)
            bucket[1] = now
            if bucket[0] >= 1.0:
                bucket[0] -= 1.0
                return True
        self.counters["shed_quarantine"] += 1
        self.report.note(
            "shed",
            key,
            error=f"{key}: quarantined for sending bad samples; admitting ≤ {self.rate:g}/s, the rest dropped",
        )
        return False

    def bad(self, key: str) -> None:
        """A bad sample on `key` (refused here or by the parser): may start its quarantine."""
        now = self.clock()
        with self._lock:
            w = self._window.get(key)
            if w is None or now - w[0] >= 1.0:
                w = self._window[key] = [now, 0]
            w[1] += 1
            if w[1] > self.limit:
                self._hot[key] = now
                if key not in self._tokens:
                    self._tokens[key] = [0.0, now]
                    self.counters["quarantined_keys"] += 1
                    self.report.note(
                        "quarantine",
                        key,
                        error=f"{key}: more than {self.limit} bad samples in 1 s; admitting ≤ {self.rate:g}/s from it",
                    )

    def release_quiet(self, quiet_s: float = 2.0) -> None:
        """Lift the quarantine of keys not over the limit for `quiet_s` (called from the fusion loop)."""
        now = self.clock()
        with self._lock:
            for key in [k for k in self._tokens if now - self._hot.get(k, 0.0) >= quiet_s]:
                del self._tokens[key]
                self.report.note("quarantine_lifted", key, error=f"{key}: no flood of bad samples for {quiet_s:g} s")
            # forget quiet keys: a peer publishing to ever new obs/<key> must not grow these tables
            for key in [k for k, w in self._window.items() if now - w[0] >= quiet_s and k not in self._tokens]:
                del self._window[key]
                self._hot.pop(key, None)

    @property
    def quarantined(self) -> list[str]:
        return sorted(self._tokens)
