"""One device's lvm.obsbatch/1 encoder: the bytes of `lvmd.obsbatch.encode`, sooner.

An acquisition node publishes a batch per device read, and most reads hold one to four
observations (a camera's blobs, one tracker reading), so `obsbatch.encode` spent most of its time
working out, batch after batch, what was the same as last time: the raw object's leaves, each
column's type code, the row format (35 µs a batch in workshop-full captures, 20 % of a core in
place). A device sends the same raw shape — the same keys, nesting and value types — batch after
batch, so a `DeviceEncoder` remembers the shapes it has seen and packs the rows of a known shape
directly. Whatever the fast path does not cover (a raw value that is not a plain bool, int, float
or str, an int beyond 64 bits, rows of different shapes or sites, an empty nested object) goes to
`obsbatch.encode`, so the bytes are always exactly its bytes (tests/unit/lvmd/test_batch_encoder.py).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from lvmd.model import Observation
from lvmd.obsbatch import (
    INT64,
    MAGIC,
    MAX_BATCH_ROWS,
    PLAIN_CODES,
    PREAMBLE,
    VERSION,
    Table,
    cached_header_text,
    encode,
    pack_row,
    row_struct,
)

#: A raw object's shape: ((key, value type or the shape of a nested object), ...).
Signature = tuple[tuple[str, Any], ...]


def signature(raw: dict[str, Any]) -> Signature | None:
    """The shape of a raw object, or None when the fast path does not take it."""
    sig: list[tuple[str, Any]] = []
    for k, v in raw.items():
        t = type(v)
        if type(k) is not str:  # obsbatch.encode keeps an object with other keys as a JSON value
            return None
        if t is dict:
            sub = signature(v) if v else None
            if sub is None:
                return None
            sig.append((k, sub))
        elif t in PLAIN_CODES:
            sig.append((k, t))
        else:
            return None
    return tuple(sig)


def _leaf_values(raw: dict[str, Any], out: list[Any]) -> list[Any]:
    """The leaves of a raw object of a known shape, depth first in key order (`lvmd.rawpaths.raw_leaves`)."""
    for v in raw.values():
        if type(v) is dict:
            _leaf_values(v, out)
        else:
            out.append(v)
    return out


def _columns(sig: Signature, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], str]]:
    out: list[tuple[tuple[str, ...], str]] = []
    for k, t in sig:
        if isinstance(t, tuple):
            out += _columns(t, (*prefix, k))
        else:
            out.append(((*prefix, k), PLAIN_CODES[t]))
    return out


@dataclass(frozen=True)
class _Shape:
    raw_cols: tuple[tuple[tuple[str, ...], str], ...]
    pack: Any  # struct.Struct.pack of the rows
    flat: bool  # no nested object: the leaves are the raw object's values
    strings: tuple[int, ...]  # leaves that are string-table indices
    ints: tuple[int, ...]  # leaves that must fit an int64

    @classmethod
    def of(cls, sig: Signature) -> _Shape:
        cols = tuple(_columns(sig))
        s: struct.Struct = row_struct(cols)
        return cls(
            cols,
            s.pack,
            all(not isinstance(t, tuple) for _, t in sig),
            tuple(i for i, (_, c) in enumerate(cols) if c == "s"),
            tuple(i for i, (_, c) in enumerate(cols) if c == "i"),
        )


class DeviceEncoder:
    """`encode(observations)` → the lvm.obsbatch/1 sample `obsbatch.encode(observations, device)`."""

    def __init__(self, device: str = "") -> None:
        self.device = device
        self._shapes: dict[Signature, _Shape] = {}
        #: batches packed by the fast path and by `obsbatch.encode` (tests and the curious)
        self.fast = self.general = 0

    def encode(self, observations: Sequence[Observation]) -> bytes:
        out = self._fast(observations)
        if out is None:
            self.general += 1
            return encode(observations, self.device)
        self.fast += 1
        return out

    def _shape(self, sig: Signature) -> _Shape:
        shape = self._shapes.get(sig)
        if shape is None:
            if len(self._shapes) >= 64:  # a device whose raw shape keeps changing: forget the old ones
                self._shapes.clear()
            shape = self._shapes[sig] = _Shape.of(sig)
        return shape

    def _fast(self, observations: Sequence[Observation]) -> bytes | None:
        n = len(observations)
        if not 0 < n <= MAX_BATCH_ROWS:
            return None
        o0 = observations[0]
        sig = signature(o0.raw)
        if sig is None:
            return None
        site, shape = o0.site, self._shape(sig)
        sensors, targets, flags, strings = Table(), Table(), Table(), Table()
        pack, flat, str_cols, int_cols = shape.pack, shape.flat, shape.strings, shape.ints
        rows = []
        for i, o in enumerate(observations):
            if i and (o.site != site or signature(o.raw) != sig):
                return None
            raw = list(o.raw.values()) if flat else _leaf_values(o.raw, [])
            for c in int_cols:
                if not -INT64 <= raw[c] < INT64:
                    return None
            for c in str_cols:
                raw[c] = strings(raw[c])
            rows.append(pack_row(pack, o, sensors, targets, flags, raw))
        tables = (site, self.device, tuple(sensors.values), tuple(targets.values), tuple(flags.values))
        text = cached_header_text(*tables, tuple(strings.values), shape.raw_cols)
        return PREAMBLE.pack(MAGIC, VERSION, len(text), n) + text + b"".join(rows)
