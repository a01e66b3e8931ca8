"""The calibration plan (TOML, docs/calibration.md): method, which sensors to estimate, the datum,
the rigid bodies moved through the stations, and the stations' time windows (issue 12 contract)."""

from __future__ import annotations

import bisect
import fnmatch
import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lvmd import tables
from lvmd.errors import SiteError

METHODS = ("network", "mscms1-anchored", "mscms1-free", "mscms1-planar", "cameras")
#: Methods this version solves; the others are named in the contract and refused clearly.
IMPLEMENTED = ("network", "mscms1-anchored", "mscms1-free", "mscms1-planar", "cameras")
DATUMS = ("fixed", "free")
#: how an MScMS-I procedure averages a station's samples of one distance (extension of the contract)
AVERAGES = ("median", "mean")


@dataclass
class Body:
    """A rigid body (artefact, probe, bar): target label → coordinates in the body frame (m)."""

    id: str
    targets: dict[str, np.ndarray]
    sigma: float = 0.0  # σ of each target coordinate (CMM), m
    tilt: str | None = None  # an inclinometer on the body (its sensor id)
    tilt_rotation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # its frame in the body's


@dataclass
class Station:
    """The body held still from t_start_ns to t_end_ns; `pose` (x, y, z, ω, φ, κ) if known."""

    id: str
    body: str
    t_start_ns: int
    t_end_ns: int
    pose: np.ndarray | None = None


@dataclass
class Length:
    """A calibrated distance between the body origins (the tips) of two stations: a bar's two ends,
    or two seats of an artefact plate (seed 003 eqs. 30–31), with its σ (m)."""

    a: str
    b: str
    d: float
    sigma: float


@dataclass
class Plan:
    method: str
    estimate: list[str]
    datum: str
    bodies: dict[str, Body]
    stations: list[Station]
    source: str = "<plan>"
    id: str = "calibration"
    document: dict[str, Any] = field(default_factory=dict)
    lengths: list[Length] = field(default_factory=list)
    average: str = "median"
    #: `network`: iterated data snooping (observations failing the w-test set aside and readmitted
    #: when they pass again); false: flagged only (an extension of the contract, default true)
    robust: bool = True

    def estimated(self, sensor_ids) -> list[str]:
        """The sensor ids (of `sensor_ids`) the plan estimates: ids or globs in `estimate`."""
        return [s for s in sensor_ids if any(fnmatch.fnmatchcase(s, pat) for pat in self.estimate)]

    def __post_init__(self) -> None:
        self._by_id = {s.id: s for s in self.stations}
        self._ordered = sorted(self.stations, key=lambda s: s.t_start_ns)
        self._starts = [s.t_start_ns for s in self._ordered]

    def station(self, station_id: str) -> Station:
        return self._by_id[station_id]

    def station_at(self, t_ns: int) -> Station | None:
        """The station whose window holds t_ns (windows do not overlap: checked at load)."""
        i = bisect.bisect_right(self._starts, t_ns) - 1
        if i >= 0 and t_ns <= self._ordered[i].t_end_ns:
            return self._ordered[i]
        return None


def _vec(v: Any, n: int, where: str, source: str) -> np.ndarray:
    numbers = isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
    if not numbers or len(v) != n:
        raise SiteError(source, where, f"expected {n} numbers, got {v!r}")
    a = np.array(v, dtype=float)
    if not np.all(np.isfinite(a)):
        raise SiteError(source, where, "not finite")
    return a


def parse_plan(doc: dict[str, Any], source: str = "<plan>") -> Plan:
    """A validated Plan from a parsed TOML document; a SiteError names the file and key."""
    cal = tables.get(doc, "calibration", "(root)", source, (dict,))
    method = tables.get(cal, "method", "calibration", source, (str,), "network")
    if method not in METHODS:
        raise SiteError(source, "calibration.method", f"expected one of {', '.join(METHODS)}, got {method!r}")
    estimate = tables.get(cal, "estimate", "calibration", source, (list,))
    if not estimate or not all(isinstance(x, str) and x for x in estimate):
        raise SiteError(source, "calibration.estimate", "expected a list of sensor ids or globs")
    datum = tables.get(cal, "datum", "calibration", source, (str,), "fixed")
    if datum not in DATUMS:
        raise SiteError(source, "calibration.datum", f"expected one of {', '.join(DATUMS)}, got {datum!r}")
    average = tables.get(cal, "average", "calibration", source, (str,), "median")
    if average not in AVERAGES:
        raise SiteError(source, "calibration.average", f"expected one of {', '.join(AVERAGES)}, got {average!r}")
    robust = tables.get(cal, "robust", "calibration", source, (bool,), True)
    bodies: dict[str, Body] = {}
    for i, b in enumerate(tables.get(cal, "body", "calibration", source, (list,))):
        where = f"calibration.body[{i}]"
        if not isinstance(b, dict):
            raise SiteError(source, where, "expected a table")
        bid = tables.get(b, "id", where, source, (str,))
        if bid in bodies:
            raise SiteError(source, f"{where}.id", f"duplicate body id {bid!r}")
        tt = tables.get(b, "targets", where, source, (dict,))
        if not tt:
            raise SiteError(source, f"{where}.targets", "a body needs at least one target")
        targets = {k: _vec(v, 3, f"{where}.targets.{k}", source) for k, v in tt.items()}
        sigma = float(tables.get(b, "sigma", where, source, (int, float), 0.0))
        if not (math.isfinite(sigma) and sigma >= 0):
            raise SiteError(source, f"{where}.sigma", f"must be ≥ 0, got {sigma}")
        tilt_rotation = (
            _vec(b["tilt_rotation"], 3, f"{where}.tilt_rotation", source) if "tilt_rotation" in b else np.zeros(3)
        )
        bodies[bid] = Body(bid, targets, sigma, tables.get(b, "tilt", where, source, (str,), None), tilt_rotation)
    stations: list[Station] = []
    for i, s in enumerate(tables.get(cal, "station", "calibration", source, (list,))):
        where = f"calibration.station[{i}]"
        if not isinstance(s, dict):
            raise SiteError(source, where, "expected a table")
        sid = tables.get(s, "id", where, source, (str,))
        body = tables.get(s, "body", where, source, (str,))
        if body not in bodies:
            raise SiteError(source, f"{where}.body", f"no body {body!r} (bodies: {', '.join(bodies)})")
        t0 = tables.get(s, "t_start_ns", where, source, (int,))
        t1 = tables.get(s, "t_end_ns", where, source, (int,))
        if t1 < t0:
            raise SiteError(source, f"{where}.t_end_ns", f"ends before it starts ({t1} < {t0})")
        pose = _vec(s["pose"], 6, f"{where}.pose", source) if "pose" in s else None
        stations.append(Station(sid, body, t0, t1, pose))
    if not stations:
        raise SiteError(source, "calibration.station", "a plan needs at least one station")
    ordered = sorted(stations, key=lambda s: s.t_start_ns)
    for a, b in itertools.pairwise(ordered):
        if b.t_start_ns <= a.t_end_ns:
            raise SiteError(source, "calibration.station", f"stations {a.id!r} and {b.id!r} overlap in time")
    if len({s.id for s in stations}) != len(stations):
        raise SiteError(source, "calibration.station", "duplicate station ids")
    lengths = []
    ids = {s.id for s in stations}
    for i, ln in enumerate(tables.get(cal, "length", "calibration", source, (list,), [])):
        where = f"calibration.length[{i}]"
        if not isinstance(ln, dict):
            raise SiteError(source, where, "expected a table")
        a, b = (tables.get(ln, k, where, source, (str,)) for k in ("a", "b"))
        for k, sid in (("a", a), ("b", b)):
            if sid not in ids:
                raise SiteError(source, f"{where}.{k}", f"no station {sid!r}")
        if a == b:
            raise SiteError(source, where, "a length needs two different stations")
        lengths.append(
            Length(
                a,
                b,
                tables.number(ln, "d", where, source, positive=True),
                tables.number(ln, "sigma", where, source, positive=True),
            )
        )
    return Plan(
        method,
        list(estimate),
        datum,
        bodies,
        stations,
        source,
        str(cal.get("id", "calibration")),
        doc,
        lengths,
        average,
        robust,
    )


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan file; every problem is a SiteError naming the file and key."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SiteError(str(path), "(file)", f"cannot read: {getattr(e, 'strerror', None) or e}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SiteError(str(path), "(file)", f"not valid TOML: {e}") from None
    return parse_plan(doc, str(path))
