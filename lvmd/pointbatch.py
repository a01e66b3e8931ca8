"""lvm.pointbatch/1: the points of one target from one fusion step in one sample (issue 13 item 2),
on `lvm/@v1/<site>/pointbatch/<target>`; docs/wire-format.md.

A tracked target updates with every observation: 1,000 points/s for a laser tracker. One zenoh
sample per point cost the fusion node a put (measured 250 µs of its loop per point when loaded,
most of it waiting for the interpreter lock back) and every subscriber a callback per point. A
batch is one JSON object:

    {"schema": "lvm.pointbatch/1", "site": S, "target": T, "points": [P, ...]}

where each P is an lvm.point/1 object without its `schema`, `site` and `target` (they are the
batch's), so `{"schema": "lvm.point/1", "site": S, "target": T, **P}` is the lvm.point/1 point,
every field kept. JSON and not a binary row: a point's `checks` are nested records of varying
length with free text (`detail`, `offending`), and the cost that batching removes is the sample,
not the text (benchmarks/pipeline.py prints both).

How a fusion node publishes (`[zenoh] point_wire`, `lvmd run --point-wire`):
- "json" (default): lvm.point/1 on point/<target>, one sample per point, as before;
- "batch": lvm.pointbatch/1 only; the points a step makes for a target go out together when the
  step ends, or sooner when `MAX_POINTS` are held or the oldest is `MAX_AGE_S` old;
- "both": the batch, then each point as lvm.point/1 with the zenoh attachment `lvmd.bus.COPY`
  (`PointFeed` skips those; a plain lvm.point/1 subscriber sees every point).
The newest point per target is answered as lvm.point/1 on a query of point/* in every mode.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from lvmd.bus import COPY
from lvmd.errors import WireError
from lvmd.model import MAX_SAMPLE_BYTES, POINT_SCHEMA, FusedPoint, dumps, parse_json
from lvmd.site import POINT_WIRES

POINTBATCH_SCHEMA = "lvm.pointbatch/1"
#: A batch holds at most this many points; a node flushes before.
MAX_POINTS = 256
#: A held point is published at most this long after it was made, however long the step.
MAX_AGE_S = 0.002
#: A batch sample is at most this large (a point with its checks is ≈ 0.6–1.5 kB).
MAX_BATCH_BYTES = MAX_POINTS * 4 * 1024
_SHARED = ("schema", "site", "target")


def encode(points: Sequence[FusedPoint]) -> str:
    """One lvm.pointbatch/1 sample of `points` (one site and target, 1..MAX_POINTS)."""
    if not 0 < len(points) <= MAX_POINTS:
        raise ValueError(f"a point batch holds 1..{MAX_POINTS} points, not {len(points)}")
    site, target = points[0].site, points[0].target
    rows = []
    for p in points:
        if p.site != site or p.target != target:
            raise ValueError(f"one batch is one target's points: {p.site}/{p.target} with {site}/{target}")
        d = p.to_dict()
        for k in _SHARED:
            del d[k]
        rows.append(d)
    return dumps({"schema": POINTBATCH_SCHEMA, "site": site, "target": target, "points": rows})


def point_dicts(payload: str | bytes) -> list[dict[str, Any]]:
    """The lvm.point/1 objects of a batch, unchecked beyond the batch's own structure (a
    subscriber that only reads them); raises WireError for a batch that is not one."""
    d = parse_json(payload, MAX_BATCH_BYTES)
    if not isinstance(d, dict) or d.get("schema") != POINTBATCH_SCHEMA:
        got = d.get("schema") if isinstance(d, dict) else type(d).__name__
        raise WireError("schema", f"expected {POINTBATCH_SCHEMA!r}, got {got!r}")
    site, target, rows = d.get("site"), d.get("target"), d.get("points")
    if not isinstance(site, str) or not isinstance(target, str):
        raise WireError("site" if not isinstance(site, str) else "target", "expected a string")
    if not isinstance(rows, list) or not 0 < len(rows) <= MAX_POINTS:
        raise WireError("points", f"expected a list of 1..{MAX_POINTS} points")
    shared = {"schema": POINT_SCHEMA, "site": site, "target": target}
    out = []
    for i, row in enumerate(rows):
        if not isinstance(row, dict) or any(k in row for k in _SHARED):
            raise WireError(f"points[{i}]", "expected an object without schema, site or target (the batch's)")
        out.append({**shared, **row})
    return out


def decode(payload: str | bytes) -> tuple[list[FusedPoint], list[tuple[int, WireError]]]:
    """The points of a batch, checked as lvm.point/1, and (index, error) of each refused one;
    raises WireError when the batch itself is refused."""
    good, bad = [], []
    for i, d in enumerate(point_dicts(payload)):
        try:
            good.append(FusedPoint.from_dict(d))
        except WireError as e:
            bad.append((i, e.located(f"points[{i}]")))
    return good, bad


def decode_point_sample(key: str, payload: bytes) -> list[dict[str, Any]]:
    """The lvm.point/1 objects of a sample on point/… or pointbatch/…; raises WireError (located
    at `key`) for one that is neither."""
    try:
        if "/pointbatch/" in key:
            return point_dicts(payload)
        d = parse_json(payload, MAX_SAMPLE_BYTES)
        if not isinstance(d, dict) or d.get("schema") != POINT_SCHEMA:
            raise WireError("schema", f"expected {POINT_SCHEMA!r}")
        return [d]
    except WireError as e:
        raise e.located(key) from None


class PointFeed:
    """Every point of a site, whichever way its fusion nodes publish them: `on_points(list)` gets
    each sample's lvm.point/1 objects (in the bus's thread), `on_bad(error)` each refused sample.
    The lvm.point/1 copies of batched points ("both") are skipped: each point arrives once."""

    def __init__(
        self,
        bus,
        on_points: Callable[[list[dict[str, Any]]], None],
        on_bad: Callable[[WireError], None] | None = None,
        keys=None,
    ) -> None:
        self.on_points = on_points
        self.on_bad = on_bad
        keys = keys or bus.keys  # another site's keys on this session (lvmd view without --site)
        self._subs = [
            bus.subscribe(keys.pointbatch("*"), self._sample),
            bus.subscribe(keys.point("*"), self._sample, skip_copies=True),
        ]

    def _sample(self, key: str, payload: bytes) -> None:
        try:
            points = decode_point_sample(key, payload)
        except WireError as e:
            if self.on_bad is not None:
                self.on_bad(e)
            return
        self.on_points(points)

    def undeclare(self) -> None:
        for s in self._subs:
            s.undeclare()


class PointPublisher:
    """A fusion node's side (module docstring): `add` each point, `flush` when a step ends (and
    whenever `due`)."""

    def __init__(self, bus, wire: str = "json", clock: Callable[[], float] = time.monotonic) -> None:
        if wire not in POINT_WIRES:
            raise ValueError(f"point_wire {wire!r}: expected one of {POINT_WIRES}")
        self.bus = bus
        self.wire = wire
        self.clock = clock
        self._held: dict[str, list[FusedPoint]] = {}
        self._n = 0
        self._since = 0.0
        #: samples and points published, by encoding (the fusion status has them)
        self.counters = {"point_samples": 0, "point_batches": 0}

    def add(self, p: FusedPoint) -> None:
        if self.wire == "json":
            self.bus.put(self.bus.keys.point(p.target), p.to_json())
            self.counters["point_samples"] += 1
            return
        if not self._n:
            self._since = self.clock()
        self._held.setdefault(p.target, []).append(p)
        self._n += 1
        if len(self._held[p.target]) >= MAX_POINTS:
            self.flush()

    def due(self) -> bool:
        return bool(self._n) and self.clock() - self._since >= MAX_AGE_S

    def flush(self) -> None:
        held, self._held, self._n = self._held, {}, 0
        for target, points in held.items():
            self.bus.put(self.bus.keys.pointbatch(target), encode(points))
            self.counters["point_batches"] += 1
            self.counters["point_samples"] += 1
            if self.wire == "both":
                for p in points:
                    self.bus.put(self.bus.keys.point(target), p.to_json(), COPY)
                    self.counters["point_samples"] += 1
