"""The wire contract: `lvm.obs/1`, `lvm.point/1` (DESIGN.md §5, §6) and their JSON form.

Every parse validates types, shapes and physical sanity and raises `WireError` naming the field,
so a bad line or sample is reported and counted, never crashes a loop, never passes silently.
The site file lives in `lvmd.site`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal, overload

import numpy as np
import orjson

from lvmd.errors import WireError


def dumps(obj: Any) -> str:
    """Compact JSON of a wire object, numpy values included. orjson rather than json.dumps: 7–10×
    faster on a point, which a tracker makes per observation (issue 13). Like strict JSON, it has
    no NaN or infinity: they are written null (json.dumps wrote the non-JSON tokens NaN, Infinity).
    What orjson refuses and JSON allows (an integer beyond 64 bits in a device's raw record) goes
    through json.dumps."""
    try:
        return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY).decode()
    except TypeError:
        return json.dumps(obj, separators=(",", ":"))


OBS_SCHEMA = "lvm.obs/1"
POINT_SCHEMA = "lvm.point/1"

#: Components present for each observation kind, in the order of `cov` (DESIGN.md §5).
KIND_COMPONENTS: dict[str, tuple[str, ...]] = {
    "distance": ("d",),
    "angles": ("theta", "phi"),
    "hybrid": ("d", "theta", "phi"),
    "tilt": ("roll", "pitch"),
}

VERDICTS = ("accepted", "rejected", "degraded")

#: The `seq` a driver gives an observation: the publishing link numbers it per (sensor, target)
#: stream (lvmd.sequence.SeqStamper), so drivers keep no counter of their own.
UNSTAMPED = 0

#: Size limits for anything read from the bus or a file (hardening: no unbounded input).
MAX_SAMPLE_BYTES = 64 * 1024
MAX_ID_LEN = 128
INT64 = 2**63


def mean_ns(stamps) -> int:
    """The mean of integer nanosecond time stamps in integer arithmetic, rounded down: ⌊Σtᵢ / n⌋.

    A point's `t_ns` is this mean of its observations' `t_ns` (docs/wire-format.md). Never through
    floating point: at 1.7·10¹⁸ ns a double keeps only multiples of 256 ns."""
    stamps = [int(t) for t in stamps]
    if not stamps:
        raise ValueError("mean_ns of no time stamps")
    return sum(stamps) // len(stamps)


def _require(d: dict, name: str) -> Any:
    if name not in d:
        raise WireError(name, "missing")
    return d[name]


@overload
def _as_str(v: Any, name: str, allow_none: Literal[False] = False) -> str: ...
@overload
def _as_str(v: Any, name: str, allow_none: bool) -> str | None: ...
def _as_str(v: Any, name: str, allow_none: bool = False) -> str | None:
    if v is None and allow_none:
        return None
    if not isinstance(v, str) or not v:
        raise WireError(name, f"expected a non-empty string, got {v!r}")
    if len(v) > MAX_ID_LEN:
        raise WireError(name, f"longer than {MAX_ID_LEN} characters")
    return v


@overload
def _as_int(v: Any, name: str, allow_none: Literal[False] = False) -> int: ...
@overload
def _as_int(v: Any, name: str, allow_none: bool) -> int | None: ...
def _as_int(v: Any, name: str, allow_none: bool = False) -> int | None:
    """An integer that fits numpy's int64 (time stamps and counters are int64 in fusion)."""
    if v is None and allow_none:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        raise WireError(name, f"expected an integer, got {v!r}")
    if not -INT64 <= v < INT64:
        raise WireError(name, f"outside the 64-bit integer range: {v}")
    return v


def _as_float(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise WireError(name, f"expected a number, got {v!r:.40}")
    try:
        f = float(v)
    except OverflowError:  # an integer beyond a double's range
        raise WireError(name, f"not finite: {v!r:.40}") from None
    if not math.isfinite(f):
        raise WireError(name, f"not finite: {v!r}")
    return f


def _opt_str(v: Any, name: str) -> str:
    """A string that may be empty (a point's `method`)."""
    if not isinstance(v, str) or len(v) > MAX_ID_LEN:
        raise WireError(name, f"expected a string of at most {MAX_ID_LEN} characters, got {v!r:.40}")
    return v


def _str_list(v: Any, name: str) -> list[str]:
    if not isinstance(v, list):
        raise WireError(name, f"expected a list of strings, got {v!r:.80}")
    return [_as_str(x, name) for x in v]


def _as_matrix(v: Any, n: int, name: str) -> np.ndarray:
    try:
        m = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise WireError(name, f"expected a {n}x{n} matrix of numbers") from None
    if m.shape != (n, n):
        raise WireError(name, f"expected a {n}x{n} matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise WireError(name, "contains a non-finite number")
    return m


def check_covariance(m: np.ndarray, name: str = "cov", rtol: float = 1e-9) -> None:
    """Raise WireError unless `m` is symmetric positive definite (book_ch6-8 §5(c) C4, E21).
    Up to 3×3 (every observation) by Sylvester's criterion in plain floats: numpy's allclose and
    cholesky cost ≈ 20 µs on a 3×3, the fusion loop checks thousands a second."""
    n = m.shape[0]
    if n > 3:
        scale = max(float(np.max(np.abs(m))), 1e-300)
        if not np.allclose(m, m.T, rtol=0.0, atol=rtol * scale):
            raise WireError(name, "not symmetric")
        try:
            np.linalg.cholesky(m)
        except np.linalg.LinAlgError:
            raise WireError(name, "not positive definite") from None
        return
    a = m.tolist()
    scale = max(max(abs(x) for x in row) for row in a) or 1e-300
    tol = rtol * scale
    for i in range(n):
        for j in range(i):
            if abs(a[i][j] - a[j][i]) > tol:
                raise WireError(name, "not symmetric")
    d1 = a[0][0]
    ok = d1 > 0
    if ok and n >= 2:
        d2 = a[0][0] * a[1][1] - a[0][1] * a[1][0]
        ok = d2 > 0
        if ok and n == 3:
            d3 = (
                a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
                - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
                + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
            )
            ok = d3 > 0
    if not ok:
        raise WireError(name, "not positive definite")


@dataclass
class Observation:
    """One `lvm.obs/1` observation (DESIGN.md §5): SI units, covariance in (d, θ, φ) order."""

    site: str
    sensor: str
    target: str | None
    t_ns: int
    seq: int
    kind: str
    values: dict[str, float]
    cov: np.ndarray
    raw: dict[str, Any] = field(default_factory=dict)
    t_device: int | float | None = None
    t_host_ns: int | None = None
    flags: list[str] = field(default_factory=list)

    @property
    def components(self) -> tuple[str, ...]:
        return KIND_COMPONENTS[self.kind]

    def vector(self) -> np.ndarray:
        return np.array([self.values[c] for c in self.components])

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "schema": OBS_SCHEMA,
            "site": self.site,
            "sensor": self.sensor,
            "target": self.target,
            "t_ns": int(self.t_ns),
            "seq": int(self.seq),
            "kind": self.kind,
        }
        for c in self.components:
            d[c] = float(self.values[c])
        d["cov"] = np.asarray(self.cov, dtype=float).tolist()
        d["raw"] = self.raw
        d["t_device"] = self.t_device
        d["t_host_ns"] = self.t_host_ns
        d["flags"] = list(self.flags)
        return d

    def to_json(self) -> str:
        return dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: Any) -> Observation:
        """Validate and build; raises WireError naming the first bad field."""
        if not isinstance(d, dict):
            raise WireError("(root)", f"expected a JSON object, got {type(d).__name__}")
        schema = _require(d, "schema")
        if schema != OBS_SCHEMA:
            raise WireError("schema", f"expected {OBS_SCHEMA!r}, got {schema!r}")
        kind = _require(d, "kind")
        if not isinstance(kind, str) or kind not in KIND_COMPONENTS:
            raise WireError("kind", f"expected one of {sorted(KIND_COMPONENTS)}, got {kind!r}")
        comps = KIND_COMPONENTS[kind]
        values = {c: _as_float(_require(d, c), c) for c in comps}
        if "d" in values and values["d"] <= 0.0:
            raise WireError("d", f"distance must be positive, got {values['d']}")
        cov = _as_matrix(_require(d, "cov"), len(comps), "cov")
        check_covariance(cov)
        raw = d.get("raw", {})
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            raise WireError("raw", "expected an object")
        flags = d.get("flags", [])
        if not isinstance(flags, list) or not all(isinstance(f, str) for f in flags):
            raise WireError("flags", "expected a list of strings")
        t_device = d.get("t_device")
        if t_device is not None and (
            isinstance(t_device, bool)
            or not isinstance(t_device, (int, float))
            or abs(t_device) >= INT64
            or not math.isfinite(t_device)
        ):
            raise WireError("t_device", f"expected a finite number or null, got {t_device!r:.40}")
        t_ns = _as_int(_require(d, "t_ns"), "t_ns")
        if t_ns < 0:
            raise WireError("t_ns", "negative timestamp")
        return cls(
            site=_as_str(_require(d, "site"), "site"),
            sensor=_as_str(_require(d, "sensor"), "sensor"),
            target=_as_str(d.get("target"), "target", allow_none=True),
            t_ns=t_ns,
            seq=_as_int(_require(d, "seq"), "seq"),
            kind=kind,
            values=values,
            cov=cov,
            raw=raw,
            t_device=t_device,
            t_host_ns=_as_int(d.get("t_host_ns"), "t_host_ns", allow_none=True),
            flags=flags,
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> Observation:
        return cls.from_dict(parse_json(text))


def bounded_lines(stream, max_bytes: int = MAX_SAMPLE_BYTES):
    """(line number, line) of a text stream, never holding more than `max_bytes` of one line: a
    longer line is yielded as None (its rest skipped), so a file without newlines cannot fill memory."""
    lineno = 0
    while True:
        line = stream.readline(max_bytes + 1)
        if not line:
            return
        lineno += 1
        if len(line) > max_bytes and not line.endswith("\n"):
            while True:  # skip to the end of this line
                rest = stream.readline(max_bytes + 1)
                if not rest or rest.endswith("\n"):
                    break
            yield lineno, None
            continue
        yield lineno, line


def _no_constant(name: str) -> Any:
    raise WireError("(root)", f"not valid JSON: {name} is not a JSON number")


def parse_json(text: str | bytes, max_bytes: int = MAX_SAMPLE_BYTES) -> Any:
    """JSON with a size limit; raises WireError instead of leaking decoder exceptions. NaN and
    Infinity (which Python's decoder accepts) are refused, and so is nesting deep enough to exhaust
    the decoder's recursion (a 64 KiB sample of brackets)."""
    if not isinstance(text, (str, bytes, bytearray)):
        raise WireError("(root)", f"expected JSON text, got {type(text).__name__}")
    if len(text) > max_bytes:
        raise WireError("(root)", f"larger than {max_bytes} bytes")
    try:
        return json.loads(text, parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise WireError("(root)", f"not valid JSON: {e}") from None
    except RecursionError:
        raise WireError("(root)", "not valid JSON: nested too deeply") from None


@dataclass
class Check:
    """One diagnostic check of a fused epoch (DESIGN.md §6 `checks`)."""

    name: str
    statistic: float | None
    threshold: float | None
    alpha: float | None
    dof: int | None
    passed: bool
    offending: list[str] = field(default_factory=list)
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        d = {
            "name": self.name,
            "statistic": _num_or_none(self.statistic),
            "threshold": _num_or_none(self.threshold),
            "alpha": self.alpha,
            "dof": self.dof,
            "passed": bool(self.passed),
            "offending": list(self.offending),
        }
        if self.detail:
            d["detail"] = self.detail
        return d

    @classmethod
    def from_dict(cls, d: Any) -> Check:
        if not isinstance(d, dict):
            raise WireError("checks", f"expected an object per check, got {d!r:.80}")
        opt = lambda k: None if d.get(k) is None else _as_float(d[k], f"checks.{k}")  # noqa: E731
        passed = d.get("passed")
        if not isinstance(passed, bool):
            raise WireError("checks.passed", f"expected true or false, got {passed!r:.40}")
        detail = d.get("detail", "")
        if not isinstance(detail, str):
            raise WireError("checks.detail", f"expected a string, got {detail!r:.40}")
        return cls(
            name=_as_str(d.get("name"), "checks.name"),
            statistic=opt("statistic"),
            threshold=opt("threshold"),
            alpha=opt("alpha"),
            dof=None if d.get("dof") is None else _as_int(d["dof"], "checks.dof"),
            passed=passed,
            offending=_str_list(d.get("offending", []), "checks.offending"),
            detail=detail,
        )


def _num_or_none(v: float | None) -> float | None:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


@dataclass
class FusedPoint:
    """One `lvm.point/1` fused point (DESIGN.md §6); `x` in m, `cov` in m²."""

    site: str
    target: str
    t_ns: int
    x: np.ndarray | None
    cov: np.ndarray | None
    method: str
    sensors: list[str]
    n_obs: int
    dof: int
    chi2: float | None
    s0: float | None
    iterations: int
    verdict: str
    checks: list[Check] = field(default_factory=list)

    def expanded_uncertainty(self, k: float = 2.0) -> float | None:
        """U = k·√tr Σ, the 3D radial expanded uncertainty (book eq. 8.90)."""
        if self.cov is None:
            return None
        return float(k * np.sqrt(np.trace(self.cov)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": POINT_SCHEMA,
            "site": self.site,
            "target": self.target,
            "t_ns": int(self.t_ns),
            "x": None if self.x is None else np.asarray(self.x, dtype=float).tolist(),
            "cov": None if self.cov is None else np.asarray(self.cov, dtype=float).tolist(),
            "method": self.method,
            "sensors": list(self.sensors),
            "n_obs": int(self.n_obs),
            "dof": int(self.dof),
            "chi2": _num_or_none(self.chi2),
            "s0": _num_or_none(self.s0),
            "iterations": int(self.iterations),
            "verdict": self.verdict,
            "checks": [c.to_dict() for c in self.checks],
        }

    def to_json(self) -> str:
        return dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: Any) -> FusedPoint:
        if not isinstance(d, dict):
            raise WireError("(root)", "expected a JSON object")
        if d.get("schema") != POINT_SCHEMA:
            raise WireError("schema", f"expected {POINT_SCHEMA!r}, got {d.get('schema')!r}")
        x = d.get("x")
        if x is not None:
            if not isinstance(x, list) or len(x) != 3:
                raise WireError("x", f"expected 3 numbers, got {x!r:.80}")
            x = np.array([_as_float(v, "x") for v in x])
        cov = d.get("cov")
        if cov is not None:
            cov = _as_matrix(cov, 3, "cov")
        verdict = d.get("verdict")
        if verdict not in VERDICTS:
            raise WireError("verdict", f"expected one of {VERDICTS}, got {verdict!r}")
        checks = d.get("checks", [])
        if not isinstance(checks, list):
            raise WireError("checks", f"expected a list, got {checks!r:.80}")
        checks = [Check.from_dict(c) for c in checks]
        return cls(
            site=_as_str(_require(d, "site"), "site"),
            target=_as_str(_require(d, "target"), "target"),
            t_ns=_as_int(_require(d, "t_ns"), "t_ns"),
            x=x,
            cov=cov,
            method=_opt_str(d.get("method", ""), "method"),
            sensors=_str_list(d.get("sensors", []), "sensors"),
            n_obs=_as_int(d.get("n_obs", 0), "n_obs"),
            dof=_as_int(d.get("dof", 0), "dof"),
            chi2=None if d.get("chi2") is None else _as_float(d["chi2"], "chi2"),
            s0=None if d.get("s0") is None else _as_float(d["s0"], "s0"),
            iterations=_as_int(d.get("iterations", 0), "iterations"),
            verdict=verdict,
            checks=checks,
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> FusedPoint:
        return cls.from_dict(parse_json(text))
