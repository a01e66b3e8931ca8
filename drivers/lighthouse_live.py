"""A live Lighthouse receiver's events → observations (issue 31 item 2): what
drivers/lighthouse_obs.py does for a whole capture in two passes, done as the events come.

- Each (gen, channel)'s OOTX bits from its syncs; once a frame's CRC is right its calibration is
  used, unless the site's sensor carries one (`lighthouse.cal`: the site's wins, as in the deck's
  driver). Observations before either are flagged `uncalibrated-station`.
- A photodiode's plane-0 and plane-1 hits of one revolution (LH1: an X then a Y sweep) make an
  `angles` observation through lvmd.sensors.rlat.lighthouse_angles, batched per report.
- σ of a plane angle: the site's `lighthouse.sigma_plane` (a capture's measured jitter, written by
  `lvmd replay --usbmon --site-out`), else one 48 MHz tick at the station's rate.
- The IMU: every `imu_every`-th sample a `tilt` observation (lighthouse_imu's model); its σ from
  the spread of the last `IMU_WINDOW` samples' changes (≥ half a count), as the capture's.
- Times: the host's at the report; `t_device` the 32-bit 48 MHz counter, for the daemon's clock model.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.lighthouse_config import DeviceConfig
from drivers.lighthouse_imu import accel_sigma_counts, imu_rotation, tilt_observation, tilts
from drivers.lighthouse_obs import LH1_REV_HZ, angles_observation, pair_span_ticks, site_calibration, station_id
from drivers.lighthouse_receiver import Event, Hit, Imu, Sync
from lvmd.model import Observation
from lvmd.sensors.lighthouse_timing import CHANNEL_HZ, TICK_HZ
from lvmd.sensors.ootx import OotxDecoder, parse_payload
from lvmd.sensors.rlat import lighthouse_angles

IMU_WINDOW = 50


@dataclass
class _Channel:
    ootx: OotxDecoder = field(default_factory=OotxDecoder)
    cal: tuple[dict, dict] | None = None
    ootx_id: int | None = None


class LiveDecoder:
    """Events of one receiver in, observations out (module docstring)."""

    def __init__(self, site: Any, config: DeviceConfig, imu_every: int = 10) -> None:
        self.site, self.config, self.imu_every = site, config, imu_every
        self.channels: dict[tuple[int, int], _Channel] = {}
        self.first: dict[tuple[int, int, int], Hit] = {}
        self.imu_raw: deque = deque(maxlen=IMU_WINDOW)
        self.imu_R = imu_rotation(config)
        self._imu_n = 0
        self.counters: dict[str, int] = {"pairs": 0, "unpaired": 0, "not_invertible": 0, "ootx_frames": 0,
                                         "ootx_not_calibration": 0, "ootx_bad_crcs": 0,
                                         "flash_not_seen": 0}  # fmt: skip

    def events(self, events: list[Event], t_ns: int) -> list[Observation]:
        pairs: list[tuple[Hit, Hit]] = []
        out: list[Observation] = []
        for e in events:
            if isinstance(e, Sync):
                self._sync(e)
            elif isinstance(e, Hit):
                p = self._pair(e)
                if p is not None:
                    pairs.append(p)
            elif isinstance(e, Imu):
                o = self._imu(e, t_ns)
                if o is not None:
                    out.append(o)
        by_station: dict[tuple[int, int], list[tuple[Hit, Hit]]] = {}
        for p in pairs:
            by_station.setdefault((p[0].gen, p[0].channel), []).append(p)
        for (gen, channel), group in by_station.items():
            out += self._angles(gen, channel, group, t_ns)
        return out

    def _sync(self, e: Sync) -> None:
        if e.gen == 2 and e.revolutions is None:
            return
        ch = self.channels.setdefault((e.gen, e.channel), _Channel())
        if ch.cal is not None:
            return
        for _ in range(max((e.revolutions or 1) - 1, 0)):
            ch.ootx.push(-1)
        payload = ch.ootx.push(e.ootx)
        if payload is None:
            self.counters["ootx_bad_crcs"] = sum(c.ootx.stats["bad_crcs"] for c in self.channels.values())
            return
        try:
            info = parse_payload(payload)
        except ValueError:
            self.counters["ootx_not_calibration"] += 1
            return
        self.counters["ootx_frames"] += 1
        ch.ootx_id, ch.cal = info.id, (info.axes[0].as_dict(), info.axes[1].as_dict())

    def _pair(self, e: Hit) -> tuple[Hit, Hit] | None:
        if e.predicted:  # as in a capture (lighthouse_obs._pairs): no σ covers its sync's drift
            self.counters["flash_not_seen"] += 1
            return None
        key = (e.gen, e.channel, e.sensor)
        if e.plane == 0:
            self.first[key] = e
            return None
        first = self.first.pop(key, None)
        if first is None or not 0 < (e.timecode - first.timecode) % (1 << 32) < pair_span_ticks(e.gen, e.channel):
            self.counters["unpaired"] += 1
            return None
        self.counters["pairs"] += 1
        return first, e

    def _angles(self, gen: int, channel: int, group: list[tuple[Hit, Hit]], t_ns: int) -> list[Observation]:
        sid = station_id(gen, channel)
        lh, cal = site_calibration(self.site, sid)
        if cal is None and (gen, channel) in self.channels:
            cal = self.channels[(gen, channel)].cal
        rev_hz = CHANNEL_HZ[channel] if gen == 2 else LH1_REV_HZ
        sigma = float(lh.get("sigma_plane", 2 * math.pi * rev_hz / TICK_HZ))
        a = np.array([[h0.angle, h1.angle] for h0, h1 in group])
        tp, cov, residual = lighthouse_angles(gen, a, sigma, cal, rev_hz)
        out = []
        for (h0, h1), v, c, r in zip(group, tp, cov, residual, strict=True):
            if not (np.all(np.isfinite(v)) and r < 1e-9):
                self.counters["not_invertible"] += 1
                continue
            hits = [{"plane": h.plane, "timecode": h.timecode, "angle": h.angle} for h in (h0, h1)]
            out.append(angles_observation(self.site.name, sid, self.config.serial, gen, channel, h0.sensor, hits,
                                          t_ns, v, c, h1.timecode, cal is not None))  # fmt: skip
        return out

    def _imu(self, e: Imu, t_ns: int) -> Observation | None:
        s = e.sample
        self.imu_raw.append(s.accel)
        self._imu_n += 1
        if self.imu_R is None or len(self.imu_raw) < 3 or self._imu_n % self.imu_every:
            return None
        raw = np.asarray(self.imu_raw, float)
        rp, sig = tilts(self.config, raw[-1:], accel_sigma_counts(raw))
        return tilt_observation(self.site.name, self.config.serial, s, t_ns, rp[0], sig[0])
