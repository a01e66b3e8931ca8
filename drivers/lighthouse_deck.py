"""`lighthouse-deck`: the Bitcraze Lighthouse deck over its UART (pyserial, 230,400 Bd; frames in
drivers/lighthouse_deck_frames.py). Each of its four photodiodes is a target `<deck>:<sensor>`,
each base station the sensor `lh2-<channel>` (Lighthouse 2) or `lh1-<n>` (Lighthouse 1), the
same ids as a capture's (drivers/lighthouse_obs.py).

Lighthouse 2 (bitstream 2): the deck has found the channel and the sync offset itself. The offset
× 8 is the 48 MHz ticks since the sync, so α = 2π·8·offset / period, where period is 48 MHz over
the channel's rate: whole thousands of ticks, 959,000 for channel 0 and so on (Bitcraze's table;
libsurvive's rates, lvmd.sensors.lighthouse_timing.CHANNEL_HZ, round the same periods).
α < π is plane 0, and its angle is α − 2π/3; otherwise plane 1, with α − 4π/3. A photodiode's
plane 0 and plane 1 of one revolution become an `angles` observation through
lvmd.sensors.rlat.lighthouse_angles.

The deck's clock is not the stations': the rotor period is measured in the deck's ticks from the
syncs' spacing (`DeckDecoder._measure_period`) and α uses it.

The factory calibration is the site's (the station's `lighthouse.cal`, as a capture's site
carries it) or, until then, the OOTX the deck decodes: one slow bit per revolution per channel.
Observations taken before either is known are flagged `uncalibrated-station`.

Lighthouse 1 (bitstream 1): the pulses go through lvmd.sensors.lighthouse_timing.Gen1Timing, the
USB receivers' decoder, after their 29-bit timestamps are extended to 32 bits.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

from drivers.base import Driver
from drivers.lighthouse_deck_frames import BAUDRATE, DeckFramer, DeckPulse
from drivers.lighthouse_obs import angles_observation, site_calibration, station_id
from drivers.options import Option, in_range, one_of, positive
from drivers.transport import open_serial, read_available
from lvmd.sensors.lighthouse_timing import CHANNEL_HZ, TICK_HZ, Gen1Timing, SweepAngle
from lvmd.sensors.ootx import OotxDecoder, parse_payload
from lvmd.sensors.rlat import LH2_LAG, lighthouse_angles


def sigma_plane(rev_hz: float, sigma_t_s: float, gen: int = 2) -> float:
    """σ of one plane angle (rad): the time's jitter and its count. A count of a clock that is not
    the stations' errs by −f or 1 − f counts (f: the true time's fraction of a count), mean 0,
    variance f(1 − f): 1/6 of a count² over f, which the rotor's phase against the deck's clock
    sets anew for each photodiode and plane (q: 1/6 MHz for LH2 sync offsets, 1/48 MHz for LH1
    timestamps)."""
    q = 1 / 6e6 if gen == 2 else 1 / TICK_HZ
    return 2 * math.pi * rev_hz * math.sqrt(q * q / 6 + sigma_t_s**2)


def period_ticks(channel: int) -> int:
    """The channel's rotor period in 48 MHz ticks (module docstring)."""
    return int(round(TICK_HZ / CHANNEL_HZ[channel], -3))


@dataclass(frozen=True)
class DeckHit:
    gen: int
    channel: int
    sensor: int
    timestamp: int  # the deck's clock
    plane: int
    angle: float


@dataclass
class _Channel:
    ootx: OotxDecoder = field(default_factory=OotxDecoder)
    last_sync48: int | None = None  # the last revolution's sync, 48 MHz ticks mod 2^25
    period: float | None = None  # the rotor period in the deck's 48 MHz ticks, measured
    cal: tuple[dict, dict] | None = None
    ootx_id: int | None = None


class DeckDecoder:
    """Pulses in, plane hits and pairs out (module docstring); sans-I/O."""

    def __init__(self, version: int = 2) -> None:
        self.version = version
        self.channels: dict[int, _Channel] = {}
        self.first: dict[tuple[int, int], DeckHit] = {}  # (channel, sensor) → its plane-0 hit
        self.gen1 = Gen1Timing()
        self._ext = 0  # v1: the 32-bit extension of the 29-bit timestamps
        self._last_ts: int | None = None
        self.counters: dict[str, int] = {"pulses": 0, "no_channel": 0, "no_offset": 0, "pairs": 0, "unpaired": 0,
                                         "ootx_frames": 0}  # fmt: skip

    def pulse(self, p: DeckPulse) -> list[tuple[DeckHit, DeckHit]]:
        """One pulse; returns the (plane 0, plane 1) pairs it completes."""
        self.counters["pulses"] += 1
        if self.version == 1:
            return self._lh1(p)
        if p.channel is None:
            self.counters["no_channel"] += 1
            return []
        if p.sync_offset is None:
            self.counters["no_offset"] += 1
            return []
        ch = self.channels.setdefault(p.channel, _Channel())
        self._slow_bit(ch, p)
        alpha = 2 * math.pi * 8 * p.sync_offset / (ch.period or period_ticks(p.channel))
        plane = int(alpha > math.pi)
        hit = DeckHit(2, p.channel, p.sensor, p.timestamp, plane, alpha - LH2_LAG[plane])
        key = (p.channel, p.sensor)
        if plane == 0:
            self.first[key] = hit
            return []
        first = self.first.pop(key, None)
        # one revolution: the plane-0 hit less than a period before (24 MHz timestamps, 24 bits)
        if first is None or not 0 < (p.timestamp - first.timestamp) % (1 << 24) < period_ticks(p.channel) // 2:
            self.counters["unpaired"] += 1
            return []
        self.counters["pairs"] += 1
        return [(first, hit)]

    def _slow_bit(self, ch: _Channel, p: DeckPulse) -> None:
        """The revolution's OOTX bit, once per revolution (its sync: the pulse's time less its offset)."""
        sync48 = (2 * p.timestamp - 8 * (p.sync_offset or 0)) % (1 << 25)
        period = period_ticks(p.channel or 0)
        if ch.last_sync48 is not None:
            d = (sync48 - ch.last_sync48) % (1 << 25)
            d = min(d, (1 << 25) - d)
            if d < period // 2:
                return  # the same revolution
            revs = round(d / period)
            for _ in range(max(revs - 1, 0)):
                ch.ootx.push(-1)
            self._measure_period(ch, d / max(revs, 1), period)
        ch.last_sync48 = sync48
        payload = ch.ootx.push(p.slow_bit or 0)
        if payload is not None:
            try:
                info = parse_payload(payload)
            except ValueError:
                return
            self.counters["ootx_frames"] += 1
            ch.ootx_id = info.id
            ch.cal = (info.axes[0].as_dict(), info.axes[1].as_dict())

    @staticmethod
    def _measure_period(ch: _Channel, sample: float, nominal: int) -> None:
        """The rotor period in the deck's clock, a running mean of the syncs' spacing: the deck's
        crystal is tens of ppm off the stations' (the angle scales with it: 23 ppm is 50-90 µrad
        here, more than the jitter); one spacing is ±8 ticks (the sync's two counts), the mean of
        the last ~50 a fraction of a ppm."""
        if abs(sample / nominal - 1) > 1e-3:
            return  # not one of this channel's revolutions
        ch.period = sample if ch.period is None else ch.period + 0.02 * (sample - ch.period)

    def _lh1(self, p: DeckPulse) -> list[tuple[DeckHit, DeckHit]]:
        if self._last_ts is not None and p.timestamp < self._last_ts and self._last_ts - p.timestamp > 1 << 28:
            self._ext += 1 << 29
        self._last_ts = p.timestamp
        out = []
        for e in self.gen1.pulse(p.sensor, (self._ext + p.timestamp) & 0xFFFFFFFF, p.width):
            if isinstance(e, SweepAngle):
                hit = DeckHit(1, e.channel, e.sensor, e.timecode, e.plane, e.angle)
                key = (e.channel, e.sensor)
                if e.plane == 0:
                    self.first[key] = hit
                elif key in self.first:
                    out.append((self.first.pop(key), hit))
                    self.counters["pairs"] += 1
        return out


class LighthouseDeckDriver(Driver):
    name = "lighthouse-deck"
    SILENCE_S = 1.5  # the deck sends a sync frame twice a second, even in the dark
    declared_options = (
        Option("bitstream", int, 2, "the deck's bitstream: 2 (LH1 and LH2, 12-byte frames) or 1", in_range(1, 2)),
        Option("deck", str, "", "the deck's id in target names <deck>:<sensor> (default: the device id)"),
        Option("sigma_t_s", float, 20e-9, "σ of a hit's time besides its count, s", positive),
        Option("calibration", str, "site", "factory calibration: the site's, else OOTX", one_of("site", "ootx")),
    )

    def __init__(self, device, site, link) -> None:
        super().__init__(device, site, link)
        self.deck = self.opt["deck"] or device.id
        self.clock_tick_s = 1.0 / (24e6 if self.opt["bitstream"] == 2 else TICK_HZ)
        self.clock_wrap = 1 << (24 if self.opt["bitstream"] == 2 else 32)

    def open(self):
        return self.io.open("serial", open_serial, self.device.transport, baudrate=BAUDRATE)

    def session(self, port, stop: threading.Event) -> str:
        framer, decoder = DeckFramer(self.opt["bitstream"]), DeckDecoder(self.opt["bitstream"])
        up, last = False, self.io.monotonic()
        seen = dict(framer.counters)
        while not stop.is_set():
            data = read_available(port)
            now = self.io.monotonic()
            if not data:
                if now - last > self.SILENCE_S:
                    return f"no frames for {self.SILENCE_S} s"
                continue
            pulses = framer.feed(data)
            if framer.counters["sync_frames"] > seen["sync_frames"] or pulses:
                last = now
                if not up:
                    self.link.connected(True)
                    up = True
            for k in ("bad_padding", "unsynced_bytes"):
                if framer.counters[k] > seen[k]:
                    self.link.count(k, framer.counters[k] - seen[k])
            seen = dict(framer.counters)
            for p in pulses:
                for pair in decoder.pulse(p):
                    self._publish(decoder, pair)
        return "stopped"

    def _publish(self, decoder: DeckDecoder, pair: tuple[DeckHit, DeckHit]) -> None:
        h0, h1 = pair
        sid = station_id(h0.gen, h0.channel)
        _, site_cal = site_calibration(self.site, sid)
        cal = None
        if self.opt["calibration"] == "site" and site_cal is not None:
            cal = site_cal
        elif h0.gen == 2 and h0.channel in decoder.channels:
            cal = decoder.channels[h0.channel].cal
        rev_hz = CHANNEL_HZ[h0.channel] if h0.gen == 2 else 60.0
        sigma = sigma_plane(rev_hz, self.opt["sigma_t_s"], h0.gen)
        tp, cov, residual = lighthouse_angles(h0.gen, np.array([h0.angle, h1.angle]), sigma, cal, rev_hz)
        if not (np.all(np.isfinite(tp)) and residual < 1e-9):
            self.link.count("not_invertible")
            return
        hits = [{"plane": h.plane, "timecode": h.timestamp, "angle": h.angle} for h in pair]
        self.link.observation(angles_observation(self.site.name, sid, self.deck, h0.gen, h0.channel, h0.sensor, hits,
                                                 self.io.now_ns(), tp, cov, h1.timestamp, cal is not None))  # fmt: skip
