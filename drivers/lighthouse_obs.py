"""A Lighthouse capture's hits → lvm.obs/1 `angles` observations and the site they belong to
(issue 31 item 3).

The capture is read twice. The first pass learns what a live driver learns over time: each base
station's OOTX calibration (the first frame whose CRC is right, from whichever device decoded it
first), each plane's angle jitter, each device's clock. The second pairs each photodiode's two
plane (LH2) or X/Y sweep (LH1) angles of one revolution and turns them into (θ, φ) with the
calibration applied, batched per station.

- Station ids depend only on the capture: `lh2-<channel>` (the channel as the receiver reports
  it) and `lh1-<n>` (libsurvive's base-station number, `lighthouse_timing.Gen1Timing`).
- Targets are `<serial>:<photodiode>`, the photodiode its modelPoints index.
- The jitter σ of a plane angle is measured, not assumed: per (device, station, photodiode,
  plane), the robust spread (1.4826 × MAD) of the angle's change from one revolution to the
  next, divided by √2; the station's σ is the median over photodiodes seen 20 times or more (a
  device that moves inflates only its own few). Without such a series the σ of one 48 MHz tick
  at the station's rate is used and the site file says so.
- Time: the device's 32-bit counter is unwrapped per device, and t_ns = the counter's time plus
  the smallest (URB time − counter time) of the capture (the least-delayed report), so
  observations keep the device's own spacing.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.lighthouse_capture import CapturedDevice, CaptureEvent, decode_capture
from drivers.lighthouse_imu import imu_tilts, tilt_sensor
from drivers.lighthouse_receiver import Hit, Imu, Sync
from lvmd.model import Observation
from lvmd.sensors.lighthouse_timing import CHANNEL_HZ, SWEEP_TICKS, TICK_HZ
from lvmd.sensors.ootx import BaseStationInfo, OotxDecoder, parse_payload
from lvmd.sensors.rlat import lighthouse_angles

MIN_SERIES = 20
LH1_REV_HZ = TICK_HZ / (2 * SWEEP_TICKS)  # 60 Hz


def station_id(gen: int, channel: int) -> str:
    return f"lh{gen}-{channel}"


@dataclass
class Station:
    id: str
    gen: int
    channel: int
    rev_hz: float
    info: BaseStationInfo | None = None
    sigma_plane: float | None = None  # rad, measured
    hits: int = 0

    @property
    def sigma(self) -> float:
        """The plane angle's σ used: measured, else one 48 MHz tick."""
        return self.sigma_plane if self.sigma_plane is not None else 2 * math.pi * self.rev_hz / TICK_HZ

    @property
    def cal(self) -> tuple[dict, dict] | None:
        return (self.info.axes[0].as_dict(), self.info.axes[1].as_dict()) if self.info else None


@dataclass
class CaptureDecode:
    site_name: str
    stations: dict[str, Station] = field(default_factory=dict)
    devices: list[CapturedDevice] = field(default_factory=list)
    observations: list[Observation] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=lambda: defaultdict(int))


class _LongCounter:
    """Unwraps a 32-bit counter that moves forward (a late value from before a wrap stays before it)."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.high = 0

    def __call__(self, tc: int) -> int:
        if self.last is not None and tc < self.last and self.last - tc > 1 << 31:
            self.high += 1 << 32
        elif self.last is not None and tc > self.last and tc - self.last > 1 << 31:
            return self.high - (1 << 32) + tc
        self.last = tc
        return self.high + tc


def _station(dec: CaptureDecode, gen: int, channel: int) -> Station:
    """The capture's station of (gen, channel), made at its first sight."""
    sid = station_id(gen, channel)
    rev_hz = CHANNEL_HZ[channel] if gen == 2 else LH1_REV_HZ
    return dec.stations.setdefault(sid, Station(sid, gen, channel, rev_hz))


def _ootx(events: list[CaptureEvent], dec: CaptureDecode) -> None:
    decoders: dict[tuple[int, str], OotxDecoder] = {}
    for ev in events:
        e = ev.event
        if not isinstance(e, Sync) or (e.gen == 2 and e.revolutions is None):
            continue
        sid = station_id(e.gen, e.channel)
        st = _station(dec, e.gen, e.channel)
        if st.info is not None:
            continue
        d = decoders.setdefault((id(ev.device), sid), OotxDecoder())
        for _ in range(max((e.revolutions or 1) - 1, 0)):
            d.push(-1)
        payload = d.push(e.ootx)
        if payload is not None:
            try:
                st.info = parse_payload(payload)
            except ValueError as err:
                dec.errors.append(f"{sid}: OOTX frame not a calibration: {err}")


def _jitter(events: list[CaptureEvent], dec: CaptureDecode) -> None:
    series: dict[tuple, list[float]] = defaultdict(list)
    for ev in events:
        e = ev.event
        if isinstance(e, Hit) and not e.predicted:
            series[(id(ev.device), e.gen, e.channel, e.sensor, e.plane)].append(e.angle)
    per_station: dict[str, list[float]] = defaultdict(list)
    for (_, gen, ch, _, _), a in series.items():
        if len(a) >= MIN_SERIES:
            d = np.diff(a)
            per_station[station_id(gen, ch)].append(1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2))
    for sid, sig in per_station.items():
        if sid in dec.stations:
            dec.stations[sid].sigma_plane = float(np.median(sig))


def _clock(events: list[CaptureEvent], dec: CaptureDecode) -> tuple[list[int], dict[int, int]]:
    """Each event's unwrapped device counter (0 for those without one) and each device's offset
    (ns) from it to the capture's time (module docstring)."""
    offsets: dict[int, int] = {}
    counters = {id(d): _LongCounter() for d in dec.devices}
    longs = []
    for ev in events:
        e = ev.event
        raw = e.sample.timecode if isinstance(e, Imu) else e.timecode
        tc = counters[id(ev.device)](raw) if id(ev.device) in counters else 0
        longs.append(tc)
        off = ev.t_ns - int(tc * 1e9 / TICK_HZ)
        offsets[id(ev.device)] = min(offsets.get(id(ev.device), off), off)
    return longs, offsets


def _pairs(events: list[CaptureEvent], dec: CaptureDecode, longs: list[int], offsets: dict[int, int]) -> list:
    """(event, plane-0 hit, plane-1 hit, t_ns) of one revolution (LH2) or one X-then-Y (LH1)."""
    last0: dict[tuple, tuple[Hit, int]] = {}
    out = []
    for ev, tc in zip(events, longs, strict=True):
        e = ev.event
        if not isinstance(e, Hit):
            continue
        if e.predicted:  # decoded as libsurvive decodes it, but no σ covers its sync's drift
            dec.counters["hits_flash_not_seen"] += 1
            continue
        key = (id(ev.device), e.gen, e.channel, e.sensor)
        if e.plane == 0:
            last0[key] = (e, tc)
            continue
        first = last0.pop(key, None)
        if first is None or not 0 < tc - first[1] < pair_span_ticks(e.gen, e.channel):
            dec.counters["hits_unpaired"] += 1
            continue
        t_ns = offsets[id(ev.device)] + int((first[1] + tc) / 2 * 1e9 / TICK_HZ)
        out.append((ev, first[0], e, t_ns))
    return out


def decode_observations(capture: str | Path, site_name: str | None = None) -> CaptureDecode:
    """The capture's observations and what the site file needs (module docstring)."""
    dec = CaptureDecode(site_name or f"lighthouse-{Path(capture).name.split('.')[0]}")
    events = list(decode_capture(capture, errors=dec.errors))
    seen: dict[int, CapturedDevice] = {}
    for ev in events:
        seen.setdefault(id(ev.device), ev.device)
    dec.devices = [d for d in seen.values() if d.receiver.config is not None]
    _ootx(events, dec)
    _jitter(events, dec)
    longs, offsets = _clock(events, dec)
    pairs = _pairs(events, dec, longs, offsets)
    by_station: dict[str, list] = defaultdict(list)
    for p in pairs:
        by_station[station_id(p[1].gen, p[1].channel)].append(p)
    obs: list[tuple[int, Observation]] = []
    for group in by_station.values():
        st = _station(dec, group[0][1].gen, group[0][1].channel)
        a = np.array([[h0.angle, h1.angle] for _, h0, h1, _ in group])
        tp, cov, residual = lighthouse_angles(st.gen, a, st.sigma, st.cal, st.rev_hz)
        ok = np.isfinite(tp).all(axis=1) & (residual < 1e-9)
        dec.counters["not_invertible"] += int((~ok).sum())
        st.hits += int(ok.sum())
        for (ev, h0, h1, t_ns), v, c, good in zip(group, tp, cov, ok, strict=True):
            if good:
                obs.append((t_ns, _observation(dec.site_name, st, ev.device, h0, h1, t_ns, v, c)))
    obs += imu_tilts(events, longs, offsets, dec.site_name, dec.counters)
    obs.sort(key=lambda x: x[0])
    for seq, (_, o) in enumerate(obs):
        o.seq = seq
        dec.observations.append(o)
    return dec


def _observation(site: str, st: Station, dev: CapturedDevice, h0: Hit, h1: Hit, t_ns: int, v, c) -> Observation:
    hits = [{"plane": h.plane, "timecode": h.timecode, "angle": h.angle} for h in (h0, h1)]
    return angles_observation(site, st.id, dev.serial or f"{dev.bus}-{dev.address}", st.gen, st.channel, h0.sensor,
                              hits, t_ns, v, c, h1.timecode, st.info is not None)  # fmt: skip


def pair_span_ticks(gen: int, channel: int) -> float:
    """How long after a photodiode's plane-0 hit its plane-1 hit of the same revolution may come,
    48 MHz ticks: one rotor period (LH2), an X and a Y sweep (LH1)."""
    return TICK_HZ / CHANNEL_HZ[channel] if gen == 2 else 2 * SWEEP_TICKS


def site_calibration(site: Any, sid: str) -> tuple[dict[str, Any], tuple[dict, dict] | None]:
    """A station's `lighthouse` table in the site (empty without the sensor) and the factory
    calibration it carries (None when it carries none)."""
    sensor = site.sensors.get(sid)
    lh = sensor.params.get("lighthouse", {}) if sensor is not None else {}
    return lh, ((dict(lh["cal"][0]), dict(lh["cal"][1])) if lh.get("cal") else None)


def angles_observation(site: str, sid: str, serial: str, gen: int, channel: int, sensor: int, hits: list[dict],
                       t_ns: int, v, c, t_device: int, calibrated: bool) -> Observation:  # fmt: skip
    """A photodiode's (θ, φ) of one revolution as lvm.obs/1 `angles`, with the issue's fixed
    `raw.lighthouse` form; flagged `uncalibrated-station` without the station's calibration."""
    raw = {"lighthouse": {"gen": gen, "serial": serial, "channel": channel, "sensor": sensor, "hits": hits}}
    return Observation(site, sid, f"{serial}:{sensor}", t_ns, 0, "angles", {"theta": float(v[0]), "phi": float(v[1])},
                       np.asarray(c), raw, t_device, None, [] if calibrated else ["uncalibrated-station"])  # fmt: skip


def site_document(dec: CaptureDecode, capture: str | Path) -> dict[str, Any]:
    """The site file a capture needs (DESIGN.md §7): a sensor per base station (pose unknown until
    `lvmd calibrate --usbmon`: zero, `calibration` says so), its OOTX calibration and measured
    jitter as its `lighthouse` intrinsics, a body per device whose targets are its photodiodes."""
    sensors = []
    for st in sorted(dec.stations.values(), key=lambda s: s.id):
        mine = [o for o in dec.observations if o.sensor == st.id]
        sig = np.median([np.sqrt(np.diag(o.cov)) for o in mine], axis=0) if mine else [st.sigma, st.sigma]
        lh: dict[str, Any] = {"gen": st.gen, "channel": st.channel, "rev_hz": st.rev_hz, "sigma_plane": st.sigma,
                              "sigma_plane_measured": st.sigma_plane is not None}  # fmt: skip
        if st.info is not None:
            lh |= {"ootx_id": f"{st.info.id:08x}", "up": list(st.info.accel), "fw_version": st.info.fw_version,
                   "cal": [st.info.axes[0].as_dict(), st.info.axes[1].as_dict()]}  # fmt: skip
        sensors.append({
            "id": st.id, "system": "lighthouse", "kind": "angles", "position": [0.0, 0.0, 0.0],
            "rotation": [0.0, 0.0, 0.0], "sigma": {"theta": float(sig[0]), "phi": float(sig[1])},
            "calibration": f"none: pose unknown; `lvmd calibrate --usbmon {Path(capture).name}` estimates it",
            "lighthouse": lh,
        })  # fmt: skip
    bodies = []
    for d in dec.devices:
        cfg = d.receiver.config
        if cfg is None:
            continue
        targets = {f"{cfg.serial}:{i}": [float(v) for v in p] for i, p in enumerate(cfg.points)}
        body: dict[str, Any] = {"id": cfg.serial, "targets": targets}
        tilt = tilt_sensor(cfg, dec.observations)
        if tilt is not None:
            sensors.append(tilt[0])
            body |= tilt[1]
        bodies.append(body)
    return {"site": {"name": dec.site_name, "epoch_window_s": 0.02}, "sensor": sensors, "body": bodies}
