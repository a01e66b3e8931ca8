"""The rows of an `lvm.obsbatch/1` batch as checked columns (issue 13 item 2): what the fusion
loop's columnar path reads instead of one `Observation` per row.

`columns(batch)` applies, in one compiled pass over the rows' bytes, every check
`obsbatch.decode_batch` applies row by row:
- structure: sensor, target, flags and kind indices inside their tables, no unknown null bits,
  raw string and JSON-value indices inside theirs;
- values (lvm.obs/1's checks): the kind's values finite, a distance positive, `t_ns` ≥ 0, a float
  `t_device` finite and inside int64, the covariance finite, symmetric to 1e-9 of its largest entry
  and positive definite by Sylvester's criterion: the same expressions in the same order, so the
  same doubles decide.
It returns None when any row fails any of them. The caller then decodes the batch row by row,
which names each refused row and its reason. So both paths accept exactly the same rows
(tests/unit/lvmd/test_obscolumns.py), and every error message has one author.

Why compiled: a live batch holds one to four rows. Done with numpy operations on columns, the
checks cost ≈ 120 µs per observation (two dozen array calls of ≈ 1 µs per batch); the loop
compiled by numba, which a fusion node loads for its tracker anyway, costs a few µs per batch.
"""

from __future__ import annotations

import functools
import json
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from lvmd.fusion.kalman import compiler
from lvmd.model import KIND_COMPONENTS, Observation
from lvmd.obsbatch import (
    FLOAT_T_DEVICE,
    INT64,
    KINDS,
    NULL_BITS,
    NULL_TARGET,
    Batch,
    RawCols,
    encode,
    read_batch,
    row_dtype,
)

#: The first CORE bytes of a row, as 8-byte words: t_ns, seq, t_host_ns, t_device_i, t_device_f,
#: v[3], cov[9], then (sensor u2, target u2, flags u2, kind u1, nulls u1) in word 17.
CORE = 144
_OFFSETS = {"t_ns": 0, "seq": 8, "t_device_f": 32, "v": 40, "cov": 64, "sensor": 136, "target": 138,
            "flags": 140, "kind": 142, "nulls": 143}  # fmt: skip
_FIELDS: Mapping[str, tuple] = row_dtype().fields or {}
if {k: _FIELDS[k][1] for k in _OFFSETS if k in _FIELDS} != _OFFSETS or row_dtype().itemsize != CORE:
    raise ImportError("lvmd.obscolumns: the lvm.obsbatch/1 row layout is not the one it reads")
#: The words are read in the host's byte order; the wire's is little-endian.
NATIVE = sys.byteorder == "little"

#: Components per kind index, and whether the first is a distance (which must be positive).
_DIM = np.array([len(KIND_COMPONENTS[k]) for k in KINDS], np.int64)
_IS_D = np.array([KIND_COMPONENTS[k][0] == "d" for k in KINDS])
_UNKNOWN_BITS = 0xFF ^ NULL_BITS
_MAX_T_DEVICE = float(INT64)  # exact: 2⁶³ is a double


@dataclass
class Columns:
    """A batch's rows, every one valid: Python lists for the per-row loop (one `tolist` per batch,
    not one conversion per value) and C-contiguous arrays the compiled tracker step takes by row."""

    batch: Batch
    t_ns: list[int]
    seq: list[int]
    #: indices into the header's `sensors` and `targets` (−1: a null target) and into `KINDS`
    sensor: list[int]
    target: list[int]
    kind: list[int]
    #: values padded to 3 (n × 3) and covariances padded to 3 × 3 (n × 3 × 3)
    v: np.ndarray
    cov: np.ndarray


def columns(b: Batch) -> Columns | None:
    """The checked columns of batch `b`, or None when a row would be refused (module docstring)."""
    if not NATIVE:  # pragma: no cover - every host lvmd runs on today is little-endian
        return None
    h, n = b.header, b.n
    offsets, tables = _indexed_raw(b.raw_cols)
    limits = (
        _NO_LIMITS
        if not tables
        else np.array([len(h["strings"]) if t < 0 else len(h["raw_values"][str(t)]) for t in tables], np.int64)
    )
    rows = np.frombuffer(b.body, np.uint8).reshape(n, -1)
    v, cov, cols = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((5, n), np.int64)
    ok = kernels().check_rows(
        rows, offsets, limits, len(h["sensors"]), len(h["targets"]), len(h["flags"]), v, cov, cols
    )
    if not ok:
        return None
    t_ns, seq, sensor, target, kind = cols.tolist()
    return Columns(b, t_ns, seq, sensor, target, kind, v, cov)


_NO_LIMITS = np.zeros(0, np.int64)


@functools.lru_cache(maxsize=256)
def _indexed_raw(raw_cols: RawCols) -> tuple[np.ndarray, tuple[int, ...]]:
    """The byte offsets in a row of the raw columns that index a table ("s": `strings`, "j": the
    column's `raw_values`), and per column its table: −1 for `strings`, else the column number."""
    fields = row_dtype(raw_cols).fields
    assert fields is not None
    picked = [(c, path, code) for c, (path, code) in enumerate(raw_cols) if code in "sj"]
    offsets = np.array([fields["r:" + json.dumps(path)][1] for _, path, _ in picked], np.int64)
    return offsets, tuple(-1 if code == "s" else c for c, _, code in picked)


def check_rows(rows, offsets, limits, n_sensors, n_targets, n_flags, v, cov, cols):
    """Check every row (module docstring) and write its columns. `rows`: the batch's row bytes
    (n × row size); `offsets`, `limits`: the u4 raw indices to check and their table sizes.
    Writes v (n × 3), cov (n × 3 × 3) and cols (5 × n: t_ns, seq, sensor, target or −1, kind).
    Returns False at the first row that fails. (Few arguments: each costs the call a type check,
    and a batch holds one to four rows.)"""
    dim, is_d = _DIM, _IS_D
    core = np.empty((rows.shape[0], CORE), np.uint8)  # each row's first CORE bytes, read as words
    for i in range(rows.shape[0]):
        for j in range(CORE):
            core[i, j] = rows[i, j]
        for j in range(offsets.shape[0]):
            o = offsets[j]
            x = rows[i, o] | (rows[i, o + 1] << 8) | (rows[i, o + 2] << 16) | (np.int64(rows[i, o + 3]) << 24)
            if x >= limits[j]:
                return False
    f, w = core.view(np.float64), core.view(np.int64)
    for i in range(rows.shape[0]):
        word = w[i, 17]
        s_i, t_i, f_i = word & 0xFFFF, (word >> 16) & 0xFFFF, (word >> 32) & 0xFFFF
        k_i, bits = (word >> 48) & 0xFF, (word >> 56) & 0xFF
        if s_i >= n_sensors or f_i >= n_flags or k_i >= dim.shape[0] or bits & _UNKNOWN_BITS:
            return False
        null_t = bits & NULL_TARGET
        if not null_t and t_i >= n_targets:
            return False
        k = dim[k_i]
        for j in range(k):
            if not math.isfinite(f[i, 5 + j]):
                return False
        if is_d[k_i] and not f[i, 5] > 0.0:
            return False
        if w[i, 0] < 0:
            return False
        if bits & FLOAT_T_DEVICE and not (math.isfinite(f[i, 4]) and abs(f[i, 4]) < _MAX_T_DEVICE):
            return False
        if not _covariance_ok(f, i, k):
            return False
        for j in range(3):
            v[i, j] = f[i, 5 + j]
        for j in range(9):
            cov[i, j // 3, j % 3] = f[i, 8 + j]
        cols[0, i], cols[1, i], cols[2, i], cols[4, i] = w[i, 0], w[i, 1], s_i, k_i
        cols[3, i] = -1 if null_t else t_i
    return True


def _covariance_ok(f, i, k):
    """Row i's k × k covariance (c0..c8 row-major from word 8) as `obsbatch._checked_values`
    judges it: finite, symmetric to 1e-9 · max|c| (1e-300 when all are zero), positive definite
    by Sylvester's criterion."""
    c0, c1, c2, c3, c4 = f[i, 8], f[i, 9], f[i, 10], f[i, 11], f[i, 12]
    c5, c6, c7, c8 = f[i, 13], f[i, 14], f[i, 15], f[i, 16]
    if k == 1:
        return math.isfinite(c0) and c0 > 0.0
    if k == 2:
        if not (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c3) and math.isfinite(c4)):
            return False
        top = max(abs(c0), abs(c1), abs(c3), abs(c4))
        tol = 1e-9 * (top if top != 0.0 else 1e-300)
        return abs(c1 - c3) <= tol and c0 > 0.0 and c0 * c4 - c1 * c3 > 0.0
    for j in range(9):
        if not math.isfinite(f[i, 8 + j]):
            return False
    top = 0.0
    for j in range(9):
        top = max(top, abs(f[i, 8 + j]))
    tol = 1e-9 * (top if top != 0.0 else 1e-300)
    if abs(c1 - c3) > tol or abs(c2 - c6) > tol or abs(c5 - c7) > tol:
        return False
    d2 = c0 * c4 - c1 * c3
    d3 = c0 * (c4 * c8 - c5 * c7) - c1 * (c3 * c8 - c5 * c6) + c2 * (c3 * c7 - c4 * c6)
    return c0 > 0.0 and d2 > 0.0 and d3 > 0.0


@functools.cache
def kernels() -> SimpleNamespace:
    """The row check compiled (lvmd.fusion.kalman.compiler), callee first, and run once on a
    batch of the live call's types (numba compiles at a first call): a fusion node with dynamic
    targets loads it at start (lvmd.fusion_loop), an acquisition node never."""
    jit = compiler()
    g = globals()
    for name in ("_covariance_ok", "check_rows"):
        g[name] = jit(g[name])
    k = SimpleNamespace(check_rows=g["check_rows"])
    one = Observation("-", "s", "t", 1, 1, "hybrid", {"d": 1.0, "theta": 0.0, "phi": 0.0}, np.eye(3), {"s": "x"})
    b = read_batch(encode([one]))
    rows = np.frombuffer(b.body, np.uint8).reshape(1, -1)
    offsets, _ = _indexed_raw(b.raw_cols)
    k.check_rows(
        rows, offsets, np.ones(1, np.int64), 1, 1, 1, np.empty((1, 3)), np.empty((1, 3, 3)), np.empty((5, 1), np.int64)
    )
    return k
