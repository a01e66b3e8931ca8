"""`lvm.obsbatch/1`: the observations of one device read in one zenoh sample (issue 13 item 1).

A batch is binary, little-endian:

    offset 0   4 bytes  magic b"LVMB"
           4   u8       format version (1)
           5   3 bytes  zero
           8   u32      H, the byte length of the JSON header
          12   u32      N, the number of observations
          16   H bytes  the header: UTF-8 JSON, padded with spaces to a multiple of 8
      16 + H   N rows   a numpy structured array of `row_dtype(header["raw"])`

The header holds what repeats: `schema`, `site`, `device`, the tables the rows index (`sensors`,
`targets` with null, `kinds`, `flags` (distinct flag lists), `strings` (of raw string columns)),
`raw`: the raw columns as [path, code] pairs (a path of keys: nested raw objects are flattened to
their leaves, e.g. ["emscon", "dVal1"]), and `raw_rows` when the rows' raw objects do not share
one shape (then every row's raw object is in the header, in row order). Raw column codes:
"i" int64, "f" float64, "b" bool, "s" an index into `strings`, "j" a JSON value per row kept in the
header's `raw_values[<column number>]`. Every field of `lvm.obs/1` round-trips exactly: the covariance as its
full 3×3 (zero-padded for 1 or 2 components), `t_device` as int, float or null, `seq` per row
(a batch may hold several streams: a camera's four blobs, a listener's beacons).

Why this encoding (measured, benchmarks/obsbatch.py): one numpy structured array decodes with one
`frombuffer` and validates with array operations, where JSON, CBOR or msgpack would build a Python
object per field; the JSON header keeps the strings readable and costs one `json.loads` per batch.

`decode` refuses a batch whose structure is wrong (truncated, oversized, inconsistent tables) with
a `WireError`, and single rows whose values are wrong (a non-positive distance, a covariance that
is not positive definite, a non-finite number), returning the rest with the row errors: one bad
observation costs that observation only, as with lvm.obs/1 samples.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lvmd.errors import WireError
from lvmd.model import KIND_COMPONENTS, MAX_ID_LEN, Observation, parse_json
from lvmd.rawpaths import nest_leaves, raw_leaves

BATCH_SCHEMA = "lvm.obsbatch/1"
MAGIC = b"LVMB"
VERSION = 1
PREAMBLE = struct.Struct("<4sB3xII")
#: A batch holds at most this many observations and bytes (publishers flush before either).
MAX_BATCH_ROWS = 4096
MAX_BATCH_BYTES = 4 * 1024 * 1024
MAX_HEADER_BYTES = 1024 * 1024

#: `nulls` bits of a row.
NULL_TARGET, NULL_T_HOST, NULL_T_DEVICE, FLOAT_T_DEVICE = 1, 2, 4, 8

#: A row: (name, numpy type, struct code, count). Packed little-endian, no padding, so a numpy
#: structured dtype and a `struct` format describe the same bytes.
CORE_FIELDS: list[tuple[str, str, str, int]] = [
    ("t_ns", "<i8", "q", 1),
    ("seq", "<i8", "q", 1),
    ("t_host_ns", "<i8", "q", 1),
    ("t_device_i", "<i8", "q", 1),
    ("t_device_f", "<f8", "d", 1),
    ("v", "<f8", "d", 3),
    ("cov", "<f8", "d", 9),
    ("sensor", "<u2", "H", 1),
    ("target", "<u2", "H", 1),
    ("flags", "<u2", "H", 1),
    ("kind", "u1", "B", 1),
    ("nulls", "u1", "B", 1),
]
#: Raw column codes: numpy type and struct code.
RAW_CODES = {"i": ("<i8", "q"), "f": ("<f8", "d"), "b": ("?", "?"), "s": ("<u4", "I"), "j": ("<u4", "I")}
KINDS = tuple(KIND_COMPONENTS)
KIND_INDEX = {k: i for i, k in enumerate(KINDS)}
#: An "i" raw column holds ints in [−INT64, INT64); a larger one travels as a JSON value.
INT64 = 2**63
#: Raw columns: (path of keys into the raw object, code); a nested object is flattened to its leaves.
RawCols = tuple[tuple[tuple[str, ...], str], ...]


NULL_BITS = NULL_TARGET | NULL_T_HOST | NULL_T_DEVICE | FLOAT_T_DEVICE
_CORE_VALUES = sum(c for *_, c in CORE_FIELDS)  # values of a row before its raw columns


@functools.lru_cache(maxsize=256)
def row_dtype(raw: RawCols = ()) -> np.dtype:
    """The rows as a numpy structured dtype (for columnar readers): the core fields, then one
    field per raw column, named "r:" + its path as JSON (e.g. `r:["emscon", "dVal1"]`)."""
    core = [(name, t) if c == 1 else (name, t, (3, 3) if name == "cov" else (c,)) for name, t, _, c in CORE_FIELDS]
    return np.dtype(core + [("r:" + json.dumps(path), RAW_CODES[code][0]) for path, code in raw])


@functools.lru_cache(maxsize=256)
def row_struct(raw: RawCols = ()) -> struct.Struct:
    """The rows as a `struct` format: the same bytes as `row_dtype(raw)`."""
    core = "".join(f"{c}{code}" if c > 1 else code for _, _, code, c in CORE_FIELDS)
    return struct.Struct("<" + core + "".join(RAW_CODES[code][1] for _, code in raw))


class Table:
    """Distinct values in first-seen order, as indices (sensors, targets, flag lists, strings)."""

    def __init__(self) -> None:
        self.index: dict[Any, int] = {}
        self.values: list[Any] = []

    def __call__(self, v: Any) -> int:
        i = self.index.get(v)
        if i is None:
            i = self.index[v] = len(self.values)
            self.values.append(v)
        return i


def _raw_code(values: list[Any]) -> str:
    """The column code that keeps every value of one raw key exactly (see the module docstring)."""
    t = type(values[0])
    if t in PLAIN_CODES and all(type(v) is t for v in values):  # one plain type: the usual column
        if t is not int or all(-INT64 <= v < INT64 for v in values):
            return PLAIN_CODES[t]
        return "j"
    if all(type(v) is bool for v in values):
        return "b"
    if all(isinstance(v, int) and not isinstance(v, bool) and -INT64 <= v < INT64 for v in values):
        return "i"
    if all(isinstance(v, float) for v in values):  # numpy's float64 too: it is a float
        return "f"
    if all(isinstance(v, str) for v in values):
        return "s"
    return "j"


#: The column code of each plain raw value type.
PLAIN_CODES: dict[type, str] = {bool: "b", int: "i", float: "f", str: "s"}
_ZEROS9 = (0.0,) * 9


def _padded(o: Observation) -> tuple[list[float], list[float]]:
    """The values (3) and the covariance (3×3, row-major) of an observation, zero-padded."""
    comps = KIND_COMPONENTS[o.kind]
    k = len(comps)
    v = [float(o.values[c]) for c in comps] + [0.0] * (3 - k)
    if k == 1:
        return v, [float(o.cov[0][0]), *_ZEROS9[1:]]
    rows = np.asarray(o.cov, dtype=float).tolist()
    cov = [x for r in rows for x in (*r, *_ZEROS9[: 3 - k])] + [0.0] * (3 * (3 - k))
    return v, cov


def pack_row(pack: Callable[..., bytes], o: Observation, sensors: Table, targets: Table, flags: Table, raw) -> bytes:
    """One row's bytes: `o`'s core fields, their strings as indices into the tables, then `raw`."""
    t_dev = o.t_device
    bits = (NULL_TARGET if o.target is None else 0) | (NULL_T_HOST if o.t_host_ns is None else 0)
    bits |= NULL_T_DEVICE if t_dev is None else FLOAT_T_DEVICE if isinstance(t_dev, float) else 0
    v, cov = _padded(o)
    return pack(
        o.t_ns,
        o.seq,
        o.t_host_ns or 0,
        t_dev if bits & (NULL_T_DEVICE | FLOAT_T_DEVICE) == 0 else 0,
        t_dev if bits & FLOAT_T_DEVICE else 0.0,
        *v,
        *cov,
        sensors(o.sensor),
        0 if o.target is None else targets(o.target),
        flags(tuple(o.flags)),
        KIND_INDEX[o.kind],
        bits,
        *raw,
    )


def encode(observations: Sequence[Observation], device: str = "") -> bytes:
    """One lvm.obsbatch/1 sample of `observations` (one site; at most MAX_BATCH_ROWS)."""
    n = len(observations)
    if not 0 < n <= MAX_BATCH_ROWS:
        raise ValueError(f"a batch holds 1..{MAX_BATCH_ROWS} observations, not {n}")
    site = observations[0].site
    sensors, targets, flags, strings = Table(), Table(), Table(), Table()
    raws = [o.raw for o in observations]
    leaves = [raw_leaves(r) for r in raws]
    paths = [p for p, _ in leaves[0]]
    shared = all(len(x) == len(paths) and all(p == q for (p, _), q in zip(x, paths, strict=True)) for x in leaves)
    if not shared:
        paths = []
    columns = list(zip(*[[v for _, v in x] for x in leaves], strict=True)) if paths else []
    raw_cols: RawCols = tuple((p, _raw_code(list(col))) for p, col in zip(paths, columns, strict=True))
    raw_values: dict[str, list[Any]] = {}
    for c, (_, code) in enumerate(raw_cols):
        if code == "j":
            raw_values[str(c)] = list(columns[c])
    pack = row_struct(raw_cols).pack
    # each row's raw values as packed: a string's index, a JSON value's row, a number itself
    plain = all(code in "ifb" for _, code in raw_cols)
    row_raws = list(zip(*columns, strict=True)) if plain and columns else None
    out = []
    for i, o in enumerate(observations):
        if o.site != site:
            raise ValueError(f"a batch is of one site: {o.site!r} after {site!r}")
        raw: Sequence[Any]
        if row_raws is not None:
            raw = row_raws[i]
        else:
            raw = [
                strings(columns[c][i]) if code == "s" else i if code == "j" else columns[c][i]
                for c, (_, code) in enumerate(raw_cols)
            ]
        out.append(pack_row(pack, o, sensors, targets, flags, raw))
    tables = (site, device, tuple(sensors.values), tuple(targets.values), tuple(flags.values), tuple(strings.values))
    if raw_values or not shared:
        text = _header_text(*tables, raw_cols, raw_values=raw_values or None, raw_rows=None if shared else raws)
    else:
        text = cached_header_text(*tables, raw_cols)
    return PREAMBLE.pack(MAGIC, VERSION, len(text), n) + text + b"".join(out)


def _header_text(site, device, sensors, targets, flags, strings, raw_cols, raw_values=None, raw_rows=None) -> bytes:
    """The header's bytes, padded with spaces to a multiple of 8."""
    header: dict[str, Any] = {"schema": BATCH_SCHEMA, "site": site, "device": device}
    header.update(sensors=list(sensors), targets=list(targets), kinds=list(KINDS))
    header.update(flags=[list(f) for f in flags], strings=list(strings), raw=[[list(p), c] for p, c in raw_cols])
    if raw_values:
        header["raw_values"] = raw_values
    if raw_rows is not None:
        header["raw_rows"] = raw_rows
    text = json.dumps(header, separators=(",", ":")).encode()
    return text + b" " * (-len(text) % 8)


cached_header_text = functools.lru_cache(maxsize=1024)(_header_text)


@dataclass
class Batch:
    """A batch read and checked for structure: its header, raw columns and row bytes."""

    header: dict[str, Any]
    raw_cols: RawCols
    n: int
    body: memoryview

    @property
    def site(self) -> str:
        return self.header["site"]

    @property
    def device(self) -> str:
        return self.header["device"]

    def rows(self) -> np.ndarray:
        """The rows as a numpy structured array (columnar readers), read-only."""
        return np.frombuffer(self.body, dtype=row_dtype(self.raw_cols), count=self.n)


def read_batch(payload: bytes, max_bytes: int = MAX_BATCH_BYTES) -> Batch:
    """The header and rows of a batch; raises WireError for a wrong structure (nothing is read then)."""
    if len(payload) > max_bytes:
        raise WireError("(batch)", f"larger than {max_bytes} bytes")
    if len(payload) < PREAMBLE.size:
        raise WireError("(batch)", f"truncated: {len(payload)} bytes, shorter than the {PREAMBLE.size}-byte preamble")
    magic, version, h, n = PREAMBLE.unpack_from(payload)
    if magic != MAGIC:
        raise WireError("(batch)", f"not an {BATCH_SCHEMA} sample (magic {magic!r}, expected {MAGIC!r})")
    if version != VERSION:
        raise WireError("(batch)", f"format version {version}, this lvmd reads {VERSION}")
    if h > MAX_HEADER_BYTES or h % 8:
        raise WireError("(batch)", f"header length {h} is not a multiple of 8 up to {MAX_HEADER_BYTES}")
    if not 0 < n <= MAX_BATCH_ROWS:
        raise WireError("(batch)", f"{n} observations, expected 1..{MAX_BATCH_ROWS}")
    end = PREAMBLE.size + h
    if len(payload) < end:
        raise WireError("(batch)", f"truncated inside the header ({len(payload)} of {end} bytes)")
    header, raw_cols = _header(bytes(payload[PREAMBLE.size : end]))
    rows = header.get("raw_rows")
    if rows is not None and len(rows) != n:
        raise WireError("raw_rows", f"{len(rows)} objects for {n} observations")
    size = row_struct(raw_cols).size
    if len(payload) - end != n * size:
        short = " (truncated)" if len(payload) - end < n * size else ""
        raise WireError("(batch)", f"{len(payload) - end} bytes of rows, expected {n} × {size} = {n * size}{short}")
    return Batch(header, raw_cols, n, memoryview(payload)[end:])


def _header(text: bytes) -> tuple[dict[str, Any], RawCols]:
    """The parsed and checked header, cached: a device sends the same one again and again. Not one
    with per-row values (`raw_values`, `raw_rows`): new in every batch, it would push the others
    out and keep ≈ 25,000 lists alive for every full garbage collection to walk (lvmd.heap)."""
    per_row = b'"raw_values"' in text or b'"raw_rows"' in text
    return _parsed_header(text) if per_row else _cached_header(text)


def _parsed_header(text: bytes) -> tuple[dict[str, Any], RawCols]:
    header = parse_json(text, MAX_HEADER_BYTES)
    return header, _check_header(header)


_cached_header = functools.lru_cache(maxsize=256)(_parsed_header)


def _ids(header: dict, name: str) -> list:
    v = header.get(name)
    if not isinstance(v, list):
        raise WireError(name, f"expected a list, got {v!r:.60}")
    for x in v:
        if not (isinstance(x, str) and 0 < len(x) <= MAX_ID_LEN):
            raise WireError(name, f"expected non-empty strings of at most {MAX_ID_LEN} characters, got {x!r:.60}")
    return v


def _check_header(header: Any) -> RawCols:
    if not isinstance(header, dict):
        raise WireError("(header)", "expected a JSON object")
    if header.get("schema") != BATCH_SCHEMA:
        raise WireError("schema", f"expected {BATCH_SCHEMA!r}, got {header.get('schema')!r:.60}")
    site = header.get("site")
    if not (isinstance(site, str) and 0 < len(site) <= MAX_ID_LEN):
        raise WireError("site", f"expected a non-empty string, got {site!r:.60}")
    if not isinstance(header.get("device"), str):
        raise WireError("device", "expected a string")
    _ids(header, "sensors")
    _ids(header, "targets")
    if header.get("kinds") != list(KINDS):
        raise WireError("kinds", f"expected {list(KINDS)}, got {header.get('kinds')!r:.80}")
    flags = header.get("flags")
    if not isinstance(flags, list) or not all(
        isinstance(f, list) and all(isinstance(s, str) for s in f) for f in flags
    ):
        raise WireError("flags", "expected a list of lists of strings")
    strings = header.get("strings")
    if not isinstance(strings, list) or not all(isinstance(s, str) for s in strings):
        raise WireError("strings", "expected a list of strings")
    raw = header.get("raw")
    if not isinstance(raw, list) or not all(
        isinstance(c, list)
        and len(c) == 2
        and isinstance(c[0], list)
        and c[0]
        and all(isinstance(k, str) for k in c[0])
        and c[1] in RAW_CODES
        for c in raw
    ):
        raise WireError("raw", f"expected [[key, ...], code] pairs with codes in {sorted(RAW_CODES)}")
    paths = [tuple(c[0]) for c in raw]
    if len(set(paths)) != len(paths) or any(p[: len(q)] == q for p in paths for q in paths if len(q) < len(p)):
        raise WireError("raw", "a raw column is named twice, or inside another")
    values = header.get("raw_values", {})
    for c, (_, code) in enumerate(raw):
        if code == "j" and not (isinstance(values, dict) and isinstance(values.get(str(c)), list)):
            raise WireError("raw_values", f"raw column {c} has no values")
    rows = header.get("raw_rows")
    if rows is not None and not (isinstance(rows, list) and all(isinstance(r, dict) for r in rows)):
        raise WireError("raw_rows", "expected a list of objects")
    if rows is not None and raw:
        raise WireError("raw_rows", "both raw columns and raw rows")
    return tuple((tuple(c[0]), c[1]) for c in raw)


def decode(payload: bytes, max_bytes: int = MAX_BATCH_BYTES) -> tuple[list[Observation], list[tuple[int, WireError]]]:
    """The observations of a batch, and (row, error) for each row refused with the field and reason
    lvm.obs/1 would give; raises WireError when the batch itself is refused (module docstring)."""
    return decode_batch(read_batch(payload, max_bytes))


def decode_batch(b: Batch) -> tuple[list[Observation], list[tuple[int, WireError]]]:
    """`decode` of a batch `read_batch` has read already."""
    h = b.header
    sensors, targets, flags, strings = h["sensors"], h["targets"], h["flags"], h["strings"]
    raw_paths = [path for path, _ in b.raw_cols]
    # the common case, flat numeric raw objects: the row's values as they are (no table, no nesting)
    flat_keys = [p[0] for p in raw_paths] if all(len(p) == 1 for p in raw_paths) else None
    plain = flat_keys is not None and all(code in "ifb" for _, code in b.raw_cols)
    raw_rows = h.get("raw_rows")
    out: list[Observation] = []
    bad: list[tuple[int, WireError]] = []
    site = h["site"]
    for i, r in enumerate(row_struct(b.raw_cols).iter_unpack(b.body)):
        t_ns, seq, t_host, t_di, t_df = r[0:5]
        s_i, t_i, f_i, k_i, bits = r[17:22]
        if s_i >= len(sensors) or f_i >= len(flags) or k_i >= len(KINDS) or bits & ~NULL_BITS:
            raise WireError("(batch)", f"row {i}: a sensor, flags, kind or null index outside its table")
        if not bits & NULL_TARGET and t_i >= len(targets):
            raise WireError("target", f"row {i}: index {t_i} outside its table of {len(targets)}")
        kind = KINDS[k_i]
        comps = KIND_COMPONENTS[kind]
        k = len(comps)
        try:
            values, cov = _checked_values(comps, r[5:8], r[8:17], k)
            if t_ns < 0:
                raise WireError("t_ns", "negative timestamp")
            if bits & FLOAT_T_DEVICE and not (math.isfinite(t_df) and abs(t_df) < INT64):
                raise WireError("t_device", f"expected a finite number or null, got {t_df!r}")
        except WireError as e:
            bad.append((i, e))
            continue
        if raw_rows is not None:
            raw = copy.deepcopy(raw_rows[i])
        elif plain and flat_keys is not None:
            raw = dict(zip(flat_keys, r[_CORE_VALUES:], strict=True))
        else:
            vals = _raw_values(b.raw_cols, r[_CORE_VALUES:], strings, h, i)
            raw = dict(zip(flat_keys, vals, strict=True)) if flat_keys is not None else nest_leaves(raw_paths, vals)
        out.append(
            Observation(
                site=site,
                sensor=sensors[s_i],
                target=None if bits & NULL_TARGET else targets[t_i],
                t_ns=t_ns,
                seq=seq,
                kind=kind,
                values=values,
                cov=cov,
                raw=raw,
                t_device=None if bits & NULL_T_DEVICE else (t_df if bits & FLOAT_T_DEVICE else t_di),
                t_host_ns=None if bits & NULL_T_HOST else t_host,
                flags=list(flags[f_i]),
            )
        )
    return out, bad


def _checked_values(comps: tuple[str, ...], v: tuple, c: tuple, k: int) -> tuple[dict[str, float], np.ndarray]:
    """Values and covariance of one row, with lvm.obs/1's checks (Observation.from_dict and
    check_covariance: finite, a positive distance, symmetric to 1e-9 relative, positive definite
    by Sylvester's criterion), on the row's floats without an intermediate array."""
    values = dict(zip(comps, v, strict=False))
    for name, x in values.items():
        if not math.isfinite(x):
            raise WireError(name, f"not finite: {x!r}")
    if comps[0] == "d" and not v[0] > 0.0:
        raise WireError("d", f"distance must be positive, got {v[0]}")
    if k == 1:
        if not math.isfinite(c[0]):
            raise WireError("cov", "contains a non-finite number")
        if not c[0] > 0.0:
            raise WireError("cov", "not positive definite")
        return values, np.array([[c[0]]])
    m = c[0:2] + c[3:5] if k == 2 else c
    if not all(math.isfinite(x) for x in m):
        raise WireError("cov", "contains a non-finite number")
    tol = 1e-9 * (max(abs(x) for x in m) or 1e-300)
    if k == 2:
        if abs(c[1] - c[3]) > tol:
            raise WireError("cov", "not symmetric")
        if not (c[0] > 0.0 and c[0] * c[4] - c[1] * c[3] > 0.0):
            raise WireError("cov", "not positive definite")
        return values, np.array(m).reshape(2, 2)
    if abs(c[1] - c[3]) > tol or abs(c[2] - c[6]) > tol or abs(c[5] - c[7]) > tol:
        raise WireError("cov", "not symmetric")
    d2 = c[0] * c[4] - c[1] * c[3]
    d3 = c[0] * (c[4] * c[8] - c[5] * c[7]) - c[1] * (c[3] * c[8] - c[5] * c[6]) + c[2] * (c[3] * c[7] - c[4] * c[6])
    if not (c[0] > 0.0 and d2 > 0.0 and d3 > 0.0):
        raise WireError("cov", "not positive definite")
    return values, np.array(c).reshape(3, 3)


def _raw_values(raw_cols: RawCols, vals: tuple, strings: list, h: dict, row: int) -> list[Any]:
    out = []
    for c, ((path, code), x) in enumerate(zip(raw_cols, vals, strict=True)):
        if code == "s":
            if x >= len(strings):
                raise WireError("strings", f"row {row}: raw {'.'.join(path)!r} index {x} outside its table")
            x = strings[x]
        elif code == "j":
            col = h["raw_values"][str(c)]
            if x >= len(col):
                raise WireError("raw_values", f"row {row}: raw {'.'.join(path)!r} index {x} outside its values")
            x = copy.deepcopy(col[x])  # one list or object per row, even if a header held it twice
        out.append(x)
    return out


def to_obs_json_lines(payload: bytes) -> list[str]:
    """The lvm.obs/1 JSON of every valid observation of a batch: the decode helper for subscribers
    that want lvm.obs/1 (docs/wire-format.md)."""
    obs, _ = decode(payload)
    return [o.to_json() for o in obs]
