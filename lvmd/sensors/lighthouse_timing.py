"""Lighthouse 2 timing (issue 31 item 1): a base station's syncs and a photodiode's hits → the
sweep angle of each hit, in libsurvive's convention (src/survive_process_gen2.c, read at 4fb6d88).

A Lighthouse 2 base station spins one rotor carrying two fan planes tilted about ±30°; the rotor
turns at its channel's rate (`CHANNEL_HZ`, 48 MHz / a whole number of ticks near 50-54 Hz) and
flashes a sync at each revolution's start. A hit Δt after the sync, T the revolution's period, is
at rotor angle α = 2π·Δt/T; the first plane sweeps the receiver for α < π and the second for
α > π, and the angle of the plane is α − 2π/3 (plane 0) or α − 4π/3 (plane 1), so that either is
0 where the receiver is straight ahead. `lvmd.sensors.rlat.lighthouse2` turns the two into
(θ, φ).

Rules taken from libsurvive, so that the decode is its decode:
- 24-bit light times are extended to 32 bits against the last IMU sample's 32-bit timecode
  (`extend_time24`);
- a sync is accepted when the time since the last accepted one is a whole number of revolutions
  within 1 Hz of the channel's rate (a sync after more than 10 missed revolutions restarts the
  channel); the period of the last accepted pair is the revolution time of the next hits, or the
  channel's nominal one when it is more than 1 Hz off;
- a hit more than 10 revolutions after its channel's last sync is dropped;
- the plane is the half-turn. libsurvive also reassigns hits within 10 % of the half-turn by the
  running mean of each plane's recent angles; `Gen2Timing` does the same with its own running mean
  (an exponential one, not libsurvive's outlier-filtered window), so those few borderline hits
  may differ (the agreement test counts them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

TICK_HZ = 48_000_000
#: The 16 Lighthouse 2 channels' rotor rates (Hz), as libsurvive lists them (`freq_per_channel`);
#: channel n is the list's n-th, 0-based.
CHANNEL_HZ = (50.0521, 50.1567, 50.3673, 50.5796, 50.6864, 50.9014, 51.0096, 51.1182,
              51.2273, 51.6685, 52.2307, 52.6894, 52.9217, 53.2741, 53.7514, 54.1150)  # fmt: skip
PLANE_OFFSET = (2 * math.pi / 3, 4 * math.pi / 3)
MAX_MISSED_REVOLUTIONS = 10
SYNC_SLACK_TICKS = 50  # a sync's own jitter is a few ticks; a wrong one (a time in the wrong 2^24 window) is far off
BORDER = 0.05  # libsurvive's m: the half-turn ± 2m·π is borderline, ± m·π undecided without a mean


def extend_time24(time24: int, reference: int) -> int:
    """A 24-bit light time as the 32-bit counter value nearest the reference (libsurvive's
    `fix_time24`: within 2^23 ticks, 175 ms, of the last IMU timecode)."""
    upper, lower = reference & 0xFF000000, reference & 0x00FFFFFF
    if lower > time24 and lower - time24 > 1 << 23:
        upper = (upper + 0x01000000) & 0xFFFFFFFF
    elif lower < time24 and time24 - lower > 1 << 23 and upper > 0:
        upper -= 0x01000000
    return upper | time24


def ticks_between(later: int, earlier: int) -> int:
    """|later − earlier| on the 32-bit counter, across its wrap (libsurvive's
    `survive_timecode_difference`)."""
    d = (later - earlier) & 0xFFFFFFFF if later > earlier else (earlier - later) & 0xFFFFFFFF
    return 0xFFFFFFFF - d if d > 0xFFFFFFFF // 2 else d


@dataclass
class _Channel:
    last_sync: int = 0  # 0: not synchronised
    period: float = 0.0  # ticks a revolution: the span between the last two accepted syncs over its revolutions
    mean: list[float] = field(default_factory=lambda: [math.nan, math.nan])  # running angle per plane


@dataclass(frozen=True)
class SweepAngle:
    channel: int
    sensor: int
    timecode: int
    plane: int
    angle: float  # rad, libsurvive's convention (module docstring)
    period_s: float  # the revolution time the angle was computed with
    #: its sync flash was not seen but placed whole slots after its station's last (Gen1Timing):
    #: the angle is libsurvive's, but carries the clocks' drift over those slots (up to ~3 mrad
    #: on the captures), which no stated σ covers
    predicted: bool = False


class Gen2Timing:
    """One receiver's view of every Lighthouse 2 channel: feed it syncs and hits in the device's
    order; it returns the hits' sweep angles. `counters` says what was set aside and why."""

    def __init__(self, smoothing: float = 0.05) -> None:
        self.channels: dict[int, _Channel] = {}
        self.smoothing = smoothing
        self.counters: dict[str, int] = {
            "syncs": 0,
            "syncs_rejected": 0,
            "syncs_restarted": 0,
            "hits": 0,
            "hits_unsynced": 0,
            "hits_too_late": 0,
            "hits_undecided": 0,
        }

    def sync(self, channel: int, timecode: int) -> int | None:
        """A sync; returns the revolutions since the last accepted one (≥ 1), 0 for the first, or
        None when it is rejected. Revolutions missed in between are the caller's OOTX gaps."""
        self.counters["syncs"] += 1
        ch = self.channels.setdefault(channel, _Channel())
        nominal = int(TICK_HZ / CHANNEL_HZ[channel])
        if ch.last_sync == 0:
            ch.last_sync = timecode
            return 0
        delta = ticks_between(timecode, ch.last_sync)
        revolutions = (delta + nominal // 2) // nominal
        skipped = revolutions - 1
        if not ch.period and skipped > MAX_MISSED_REVOLUTIONS:
            # nothing to check a long span against (2^25 ticks, a time two 24-bit windows off, is
            # 34.99 revolutions of channel 0: within libsurvive's 1 Hz): start again from this one
            ch.last_sync = timecode
            self.counters["syncs_restarted"] += 1
            return 0
        last = (delta - nominal * skipped) & 0xFFFFFFFF  # the last revolution, if the others were nominal
        # libsurvive's test (the last revolution within 1 Hz, 2 %), then: whole revolutions of the
        # period known so far, within a sync's jitter and that period's own error (1e-5)
        off = abs(delta - revolutions * ch.period) if ch.period else 0.0
        if last == 0 or abs(TICK_HZ / last - CHANNEL_HZ[channel]) > 1.0 or off > SYNC_SLACK_TICKS + 1e-5 * delta:
            if skipped > MAX_MISSED_REVOLUTIONS:
                ch.last_sync, ch.period = 0, 0.0
            self.counters["syncs_rejected"] += 1
            return None
        # the period is the span over its revolutions: the nominal rate's whole ticks are not the
        # rotor's (channel 4: 946,999 against the simulator's 947,000), and over missed syncs the
        # last revolution alone would carry their difference, times the revolutions missed
        ch.period, ch.last_sync = delta / revolutions, timecode
        return revolutions

    def hit(self, channel: int, sensor: int, timecode: int, half_tick: bool = False) -> SweepAngle | None:
        """The sweep angle of a hit (module docstring), or None (counted) without a usable sync."""
        self.counters["hits"] += 1
        ch = self.channels.get(channel)
        if ch is None or ch.last_sync == 0:
            self.counters["hits_unsynced"] += 1
            return None
        delta = ticks_between(timecode, ch.last_sync)
        t = delta / TICK_HZ + (0.5 / TICK_HZ if half_tick else 0.0)
        hz = TICK_HZ / ch.period if ch.period else math.inf
        if abs(hz - CHANNEL_HZ[channel]) > 1.0:
            hz = CHANNEL_HZ[channel]
        revolutions = delta // int(TICK_HZ / CHANNEL_HZ[channel])
        if revolutions > MAX_MISSED_REVOLUTIONS:
            self.counters["hits_too_late"] += 1
            return None
        t -= revolutions / hz
        alpha = 2 * math.pi * t * hz
        plane = self._plane(ch, alpha)
        if plane is None:
            self.counters["hits_undecided"] += 1
            return None
        angle = alpha - PLANE_OFFSET[plane]
        m = ch.mean[plane]
        ch.mean[plane] = angle if math.isnan(m) else m + self.smoothing * (angle - m)
        return SweepAngle(channel, sensor, timecode, plane, angle, 1.0 / hz)

    def _plane(self, ch: _Channel, alpha: float) -> int | None:
        naive = int(alpha > math.pi)
        if not math.pi * (1 - 2 * BORDER) < alpha < math.pi * (1 + 2 * BORDER):
            return naive
        err = [abs(alpha - PLANE_OFFSET[p] - ch.mean[p]) for p in (0, 1)]
        err = [1.0 if math.isnan(e) else e for e in err]
        if min(err) <= 0.1:
            return int(err[1] < err[0])
        if math.pi * (1 - BORDER) < alpha < math.pi * (1 + BORDER):
            return None
        return naive


# --- Lighthouse 1 -------------------------------------------------------------------------------
#: Lighthouse 1: a sweep Δt after its station's sync flash is at angle π·(Δt/SWEEP_TICKS − 1/2)
#: (the rotor turns half a revolution in 400,000 ticks: 60 Hz).
SWEEP_TICKS = 400_000
PAIR_TICKS = 20_000  # the second station's flash follows the first's by this much
SYNC_LENGTHS = (2250, 6750)  # a pulse this long (ticks) is a sync flash; shorter ones are sweeps
MAX_SWEEP_LENGTH = 10_000  # longer pulses are not a rotor's sweep (libsurvive's bound too)
SKIP, DATA, AXIS = 4, 2, 1  # the bits of a flash's code
#: who sweeps in successive slots with two stations: station 0's X and Y, then station 1's (one
#: station alone: the first two); read from the captures' flash codes
SLOT_CYCLE = ((0, 0), (0, 1), (1, 0), (1, 1))
MAX_PREDICTED_SLOTS = 8  # a sweep is placed in a slot without a flash seen up to this many slots on


def flash_code(length: int) -> int:
    """A sync flash's code from the longest of its pulses: 62.5 µs + 10.4 µs per code step
    (3000 + 500·code ticks); bits SKIP, DATA, AXIS. On the Lighthouse 1 capture the longest pulse
    of every flash seen by three photodiodes or more is 50-100 ticks over its step, a tenth to a
    fifth of one. (libsurvive's ACODE_TIMING is 250 ticks shorter; it reads only the DATA bit from
    the length, SKIP and AXIS from the flash's place in its cycle.)"""
    return min(max(round((length - 3000) / 500), 0), 7)


def _signed(d: int) -> int:
    """A difference of two 32-bit counter values as a signed number of ticks."""
    return ((d + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)


@dataclass
class _Flash:
    t: int  # the earliest rising edge among the photodiodes that saw it
    length: int  # the longest of their pulses (the code is read from it)
    pulses: int = 1
    station: int = 0  # 0: the second of a slot (or a station alone), 1: the first of a pair
    code: int = 0
    second: bool = False
    predicted: bool = False  # not seen: its time is its station's last flash plus whole slots


@dataclass(frozen=True)
class FlashSeen:
    """A closed sync flash: the station it came from, its code (SKIP, DATA, AXIS), its OOTX bit."""

    station: int
    timecode: int
    length: int
    code: int

    @property
    def ootx(self) -> int:
        return (self.code & DATA) >> 1


class Gen1Timing:
    """One receiver's Lighthouse 1 pulses → sync flashes and sweep angles (issue 31 item 1).

    Each 400,000-tick slot opens with one flash per base station, 20,000 ticks apart; the station
    whose flash has SKIP clear then sweeps the room, about AXIS. A sweep's Δt runs from that
    station's flash to the middle of the photodiode's pulse. Per sweep, each photodiode keeps its
    longest pulse, and the sweep keeps the pulses between a quarter and three times the sweep's
    mean length (shorter and longer ones are reflections and overlaps: libsurvive's filter, the
    same bounds). Stations are numbered as libsurvive numbers them: 1 the first flash of a slot,
    0 the second; a station that never has a partner is 0. A flash whose partner was missed is
    numbered by its place in the slot. A receiver that misses a slot's flashes (a moving wand
    does) still sees its sweep: the slot's sweeper is the next in SLOT_CYCLE after the last slot
    whose sweeper was seen, and its flash is placed whole slots after that station's last one, as
    libsurvive places it (up to MAX_PREDICTED_SLOTS slots on)."""

    def __init__(self, min_length: int = 100) -> None:
        self.min_length = min_length
        self.flash: _Flash | None = None  # the flash being gathered
        self.last: dict[int, _Flash] = {}  # each station's last closed flash
        self.previous: _Flash | None = None
        self.paired = False
        self.sweep: dict[int, tuple[int, int]] = {}  # sensor → (timecode, length) of this sweep
        self.sweeper: _Flash | None = None
        self.slot: tuple[int, int] | None = None  # (start, SLOT_CYCLE index) of the last seen sweeper's slot
        self.counters: dict[str, int] = {"pulses": 0, "flashes": 0, "sweep_pulses": 0, "hits": 0,
                                         "hits_filtered": 0, "hits_unsynced": 0,
                                         "slots_predicted": 0}  # fmt: skip

    def pulse(self, sensor: int, timecode: int, length: int) -> list[SweepAngle | FlashSeen]:
        """One light pulse (modelPoints index, rising edge, width in ticks); returns what it closed."""
        self.counters["pulses"] += 1
        out: list[SweepAngle | FlashSeen] = []
        if SYNC_LENGTHS[0] <= length <= SYNC_LENGTHS[1]:
            f = self.flash
            if f is not None and ticks_between(timecode, f.t) <= f.length:
                f.t, f.length, f.pulses = min(f.t, timecode), max(f.length, length), f.pulses + 1
                return out
            out += self._close_flash()
            out += self._close_sweep()
            self.flash = _Flash(timecode, length)
            return out
        out += self._close_flash()
        if self.sweeper is not None and ticks_between(timecode, self.sweeper.t) > SWEEP_TICKS:
            out += self._close_sweep()  # the slot ended without a flash seen: its sweep is complete
            self.sweeper = None
        if self.sweeper is None and length < MAX_SWEEP_LENGTH:
            self.sweeper = self._predicted_sweeper(timecode)
        if length < MAX_SWEEP_LENGTH:
            self.counters["sweep_pulses"] += 1
            if self.sweeper is None:
                self.counters["hits_unsynced"] += 1
            elif length > self.sweep.get(sensor, (0, 0))[1]:
                self.sweep[sensor] = (timecode, length)
        return out

    def _close_flash(self) -> list[SweepAngle | FlashSeen]:
        f, self.flash = self.flash, None
        if f is None:
            return []
        self.counters["flashes"] += 1
        f.code = flash_code(f.length)
        p = self.previous
        f.second = p is not None and not p.second and abs(ticks_between(f.t, p.t) - PAIR_TICKS) < PAIR_TICKS // 4
        if f.second and p is not None:
            self.paired = True
            p.station = 1  # the first of its pair (a lone station's flash until now)
            self.last[1] = p
        f.station = 0 if f.second or not self.paired else self._lone_station(f)
        self.previous = f
        self.last[f.station] = f
        if not f.code & SKIP:
            self.sweeper = f
            role = (f.station, f.code & AXIS)
            if self.paired or f.station == 0:
                self.slot = (
                    (f.t - (PAIR_TICKS if f.station == 0 and self.paired else 0)) & 0xFFFFFFFF,
                    SLOT_CYCLE.index(role),
                )
        elif self.sweeper is not None and ticks_between(f.t, self.sweeper.t) > SWEEP_TICKS // 2:
            self.sweeper = None  # a new slot began and its sweeper's flash is not seen yet
        return [FlashSeen(f.station, f.t, f.length, f.code)]

    def _predicted_sweeper(self, t: int) -> _Flash | None:
        """The sweeper of the slot `t` falls in when none of its flashes was seen (class docstring)."""
        if self.slot is None:
            return None
        start, role = self.slot
        k, into = divmod(_signed(t - start), SWEEP_TICKS)
        if not 1 <= k <= MAX_PREDICTED_SLOTS or into < 2 * PAIR_TICKS:
            return None  # too far on, or where the slot's flashes are (72° off the axis and more)
        station, axis = SLOT_CYCLE[(role + k) % (4 if self.paired else 2)]
        g = self.last.get(station)
        if g is None:
            return None
        at = start + k * SWEEP_TICKS + (PAIR_TICKS if station == 0 and self.paired else 0)
        slots = round(_signed(at - g.t) / SWEEP_TICKS)
        self.counters["slots_predicted"] += 1
        return _Flash((g.t + slots * SWEEP_TICKS) & 0xFFFFFFFF, 0, 0, station, axis, predicted=True)

    def _lone_station(self, f: _Flash) -> int:
        """The station of a flash whose partner was not seen: 0 if it comes PAIR_TICKS into a slot
        after the last flash seen (the first of its pair was missed), else 1."""
        ref = max(self.last.values(), key=lambda g: g.t, default=None)
        if ref is None:
            return 1
        slot_start = ref.t - (PAIR_TICKS if ref.station == 0 else 0)
        phase = (f.t - slot_start) % SWEEP_TICKS
        return 0 if abs(phase - PAIR_TICKS) < PAIR_TICKS // 2 else 1

    def _close_sweep(self) -> list[SweepAngle | FlashSeen]:
        hits, self.sweep = self.sweep, {}
        s = self.sweeper
        if s is None or not hits:
            return []
        lengths = [n for _, n in hits.values() if n > self.min_length]
        if not lengths:
            return []
        mean4 = (sum(lengths) + 2 * len(lengths)) // (4 * len(lengths))
        upper = 3 * ((sum(lengths) + len(lengths) // 2) // len(lengths))
        out: list[SweepAngle | FlashSeen] = []
        for sensor, (t, n) in sorted(hits.items()):
            dt = ticks_between(t + n // 2, s.t)
            if not mean4 <= n <= upper or not 0 < dt <= SWEEP_TICKS:
                self.counters["hits_filtered"] += 1
                continue
            self.counters["hits"] += 1
            out.append(SweepAngle(s.station, sensor, t, s.code & AXIS, math.pi * (dt / SWEEP_TICKS - 0.5),
                                  2 * SWEEP_TICKS / TICK_HZ, s.predicted))  # fmt: skip
        return out
