"""lvm.obsnode/1: the lvm.obsbatch/1 batches of one acquisition node's flush in one zenoh sample
(`[zenoh] obs_wire = "node"`; docs/wire-format.md).

Why: a zenoh sample costs ≈ 60–80 µs in the publisher and as much in every subscriber, whatever it
holds (benchmarks/pipeline.py's floors), and the workshop's devices deliver one to three
observations per read, so a sample per device read still paid that per observation or two. The
node's flusher wakes when its oldest held observation is `max_age_s` (1 ms) old and publishes what
every device holds then: one sample instead of one per device (docs/performance.md, "a sixth
session").

Layout (little-endian): magic b"LVMN", version u8 (1), count u16, then `count` times a u32 length
and that many bytes of one lvm.obsbatch/1 sample, unchanged: a subscriber that knows lvm.obsbatch/1
splits and decodes each part as it would a sample on `obsbatch/<device>` (`split`). Sequence
numbers, covariances and raw fields are the parts' own; nothing is added or lost.
"""

from __future__ import annotations

import struct

from lvmd.errors import WireError
from lvmd.obsbatch import MAX_BATCH_BYTES

SCHEMA = "lvm.obsnode/1"
MAGIC = b"LVMN"
VERSION = 1
_HEAD = struct.Struct("<4sBH")
_LEN = struct.Struct("<I")
#: Parts in one sample at most (a node with more devices than this sends several samples).
MAX_PARTS = 1024
#: A sample is closed once it holds this many bytes (so it holds at most this plus one part).
JOIN_BYTES = MAX_BATCH_BYTES
#: Bytes of one sample at most, refused above (a part is an lvm.obsbatch/1 sample, ≤ MAX_BATCH_BYTES).
MAX_NODE_BYTES = 2 * MAX_BATCH_BYTES + 64


def join(parts: list[bytes]) -> list[bytes]:
    """lvm.obsnode/1 samples holding `parts` (lvm.obsbatch/1 samples), in order: one sample unless
    they exceed MAX_PARTS or JOIN_BYTES."""
    out: list[bytes] = []
    chunk: list[bytes] = []
    size = _HEAD.size
    for p in parts:
        if chunk and (len(chunk) >= MAX_PARTS or size >= JOIN_BYTES):
            out.append(_pack(chunk))
            chunk, size = [], _HEAD.size
        chunk.append(p)
        size += _LEN.size + len(p)
    if chunk:
        out.append(_pack(chunk))
    return out


def _pack(parts: list[bytes]) -> bytes:
    return _HEAD.pack(MAGIC, VERSION, len(parts)) + b"".join(_LEN.pack(len(p)) + p for p in parts)


def split(payload: bytes) -> list[bytes]:
    """The lvm.obsbatch/1 samples of an lvm.obsnode/1 sample; a sample that is truncated, too large,
    of another version or with bytes after its last part is refused whole (WireError)."""
    if len(payload) > MAX_NODE_BYTES:
        raise WireError("(node)", f"{len(payload)} bytes, more than {MAX_NODE_BYTES}")
    if len(payload) < _HEAD.size:
        raise WireError("(node)", f"truncated: {len(payload)} bytes, shorter than the {_HEAD.size}-byte header")
    magic, version, n = _HEAD.unpack_from(payload)
    if magic != MAGIC:
        raise WireError("(node)", f"not an {SCHEMA} sample (it starts with {magic!r})")
    if version != VERSION:
        raise WireError("(node)", f"version {version}; this lvmd reads {SCHEMA} version {VERSION}")
    parts, i = [], _HEAD.size
    for k in range(n):
        if i + _LEN.size > len(payload):
            raise WireError("(node)", f"truncated: part {k} of {n} has no length")
        (size,) = _LEN.unpack_from(payload, i)
        i += _LEN.size
        if i + size > len(payload):
            raise WireError("(node)", f"truncated: part {k} of {n} says {size} bytes, {len(payload) - i} left")
        parts.append(payload[i : i + size])
        i += size
    if i != len(payload):
        raise WireError("(node)", f"{len(payload) - i} bytes after the last of its {n} parts")
    return parts
