"""What an undetermined calibration says (issue 34 item 2): the sensors, stations and targets whose
parameters the observations left and the datum do not fix, what each one has, and what to add.
Raised instead of the linear algebra's "Factor is exactly singular"."""

from __future__ import annotations

from collections import Counter, defaultdict
from typing import Any

import numpy as np

from lvmd.calibration.stations import CalibrationError

#: a lvmd.calibration.network.Network (not imported: it imports this module)
Network = Any


def _blocks(net: Network) -> list[tuple[int, int, str, str]]:
    """(first column, size, what, id) of every block of unknowns."""
    L = net.layout
    out = []
    for s, c in L.sensor_col.items():
        out.append((c, 3 if net.site.sensors[s].kind == "distance" else 6, "sensor", s))
    for st, c in L.station_col.items():
        if c >= 0:
            out.append((c, 6, "station", st))
    for (b, label), c in L.target_col.items():
        out.append((c, 3, "target", f"{b}:{label}"))
    return out


def named_blocks(blocks: list[tuple[int, int, str, str]], columns: np.ndarray) -> dict[str, list[str]]:
    """The ids, per kind of block ("sensor", "station", …), of the blocks that hold any of `columns`."""
    cols = {int(c) for c in columns}
    named: dict[str, list[str]] = defaultdict(list)
    for c0, size, what, ident in blocks:
        if cols & set(range(c0, c0 + size)):
            named[what].append(ident)
    return named


def bundle_error(blocks: list[tuple[int, int, str, str]], columns: np.ndarray, remedy: str) -> CalibrationError:
    """The short form for a solver without per-sensor bookkeeping (the camera bundle)."""
    named = named_blocks(blocks, columns)
    what = "; ".join(f"{kind}(s) {', '.join(ids)}" for kind, ids in named.items()) or f"{len(columns)} parameter(s)"
    return CalibrationError(f"the calibration is undetermined: the observations left do not fix {what}. {remedy}")


def _snooped(net: Network) -> Counter[str]:
    """Per sensor, its observations that data snooping set aside (row weight 0)."""
    out: Counter[str] = Counter()
    rows = iter(net._observation_rows())
    for g in net.groups.values():
        for s in g.sensor:
            if not np.any(net.row_weight[next(rows)]):
                out[s] += 1
    return out


def undetermined_error(net: Network, columns: np.ndarray) -> CalibrationError:
    """A CalibrationError (exit 2) naming what `columns` of x belong to, with each sensor's and
    station's observations in the stations kept and the stations set aside."""
    named = named_blocks(_blocks(net), columns)
    per_station: Counter[str] = Counter()
    stations_of: dict[str, set[str]] = defaultdict(set)
    for o, st in net.assigned.obs:
        per_station[st] += 1
        stations_of[o.sensor].add(st)
    snooped = _snooped(net)
    n_obs = Counter(o.sensor for o, _ in net.assigned.obs)

    def sensor(s: str) -> str:
        aside = snooped.get(s, 0)
        why = f", {aside} of its {n_obs[s]} observations set aside by data snooping" if aside else ""
        return f"{s} ({net.assigned.per_sensor[s]} equation(s) at {len(stations_of[s])} station(s){why})"

    parts = []
    if named["sensor"]:
        parts.append("sensor(s) " + ", ".join(sensor(s) for s in named["sensor"]))
    if named["station"]:
        parts.append("station(s) " + ", ".join(f"{st} ({per_station[st]} observation(s))" for st in named["station"]))
    if named["target"]:
        parts.append("target(s) " + ", ".join(named["target"]))
    what = "; ".join(parts) or f"{len(columns)} parameter(s) (a datum the held sensors and stations do not fix)"
    held = [s for s in getattr(net, "held", []) if net.site.sensors[s].kind != "tilt"]
    blind_held = [s for s in held if not stations_of.get(s)]
    if held and len(blind_held) == len(held):
        what += (
            f" (the frame: the held sensor(s) {', '.join(held)} see none of the stations kept, so nothing "
            "ties the others to it)"
        )
    dropped = getattr(net, "dropped_stations", {}) or {}
    aside = (
        f" {len(dropped)} station(s) were set aside before the adjustment ({', '.join(dropped)}): "
        f"{next(iter(dropped.values()))}."
        if dropped
        else ""
    )
    if any(snooped.get(s, 0) == n_obs[s] for s in named["sensor"]):
        aside += (
            " Data snooping set aside every observation of a sensor: the adjustment converged where "
            "those observations do not fit, which a start far from the truth does."
        )
    return CalibrationError(
        f"the calibration is undetermined: the observations left and the datum do not fix {what}.{aside} "
        "Add stations at which each of these sensors sees the body together with sensors already "
        "fixed (a held sensor, or one seen at other stations), or bring their site-file poses nearer "
        "the truth so that the stations can be started (the start uses the site file's poses)."
    )


def unstartable_error(dropped: dict[str, str]) -> CalibrationError:
    """No station's body pose could be started: the stations grouped by reason, and what to do."""
    by_reason: dict[str, list[str]] = defaultdict(list)
    for station, why in dropped.items():
        by_reason[why].append(station)
    why = "; ".join(f"{', '.join(ids)}: {reason}" for reason, ids in by_reason.items())
    rough = any("rough poses" in reason for reason in by_reason)
    return CalibrationError(
        f"no station's body pose can be started ({why})"
        + (
            ". The start localises each station's targets with the site file's poses: bring the "
            "estimated sensors' poses nearer the truth (within tens of centimetres and degrees), or hold "
            "a sensor that sees every station"
            if rough
            else ""
        )
    )
