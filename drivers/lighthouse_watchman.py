"""Lighthouse receivers behind a Watchman radio (issue 31 item 2): the reports a Watchman dongle
(28de:2101) or an Index controller's own radio (28de:2102) hands over, as libsurvive decodes them
(src/driver_vive.c: `survive_handle_watchman`, `handle_watchman_v2`, `read_event`,
`read_imu_data`, `read_light_data`).

Reports: `0x23` carries one radio packet of 29 bytes, `0x24` two, `0x26` says the device turned
off. A packet is `u8 time MSB, u8 size, u8 time LSB`, then `size − 1` bytes of payload. The 16-bit
packet time is bits 16-31 of the device's 48 MHz counter.

Two payload layouts:

- **v1**, a Vive wand or first-generation tracker on Lighthouse 1. An optional event first (a byte
  whose top three bits are set): `0xE2` a heartbeat (the rest is skipped); `1111 -tmb` an input
  event with a button byte, a trigger byte and a 4-byte touchpad, each when its bit is set
  (`1111 0000`: an `0xA1` byte and 7 bytes of finger proximity); `1110 I??b` a status event, a
  battery byte when b, then possibly another event; I: 13 bytes of IMU after it (a time byte,
  then `i16 accel[3], i16 gyro[3]`: the sample's 32-bit time is `MSB LSB byte 00`). The rest is
  Lighthouse 1 light (below).
- **v2**, every other device, and every device on Lighthouse 2: a flags byte `IMPL ????` (I: the
  IMU as above first; M: a metadata marker, `0x80` and a battery byte, `0x20` and one byte, `0x30`
  and two; P: an input flags byte and its input, as v1's; L: light follows). `0xE2` is a
  heartbeat. The light is v1's in raw mode 0 and the raw-mode-1 item stream of report `0x28`
  (lighthouse_reports.raw1_items) in raw mode 1, which Lighthouse 2 needs.

Lighthouse 1 light (raw mode 0) is compressed: sensor bytes `sssss eee` from the front (a
photodiode and how many edges its pulse straddles), the 24 low bits of the last edge's time in
the last three bytes, and before them the time differences back to each earlier edge, read
backwards, each a variable-length quantity whose last byte has bit 7 set. Each pulse ends on
the first unused edge time and starts `e + 1` edges before it. Pulses are handled by start time,
oldest first, as libsurvive handles them. A 24-bit time is placed on the 32-bit
counter nearest the last IMU time.

The radio's raw mode is the host's choice: a SET_REPORT 0x3ff `ff 87 06 01 m 00 02 r …` sets raw
mode 0 (m = 0), 1 or 2 (r = 1); the next 10 packets are the old mode's and are skipped. After any
control request to the device, v2 light is set aside until 19 packets in a row came without light
(at most 200 packets): the device's light after a request is not yet the new mode's. Both are
libsurvive's rules, kept so that the decode is libsurvive's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

from drivers.lighthouse_reports import Gen2Hit, Gen2Sync, ImuSample, LightPulse, ReportError, raw1_items

REPORT_RF = 0x23
REPORT_RF_X2 = 0x24
REPORT_RF_TURN_OFF = 0x26
PACKET_BYTES = 29
SET_REPORT_RF = (0x21, 0x09, 0x03FF)  # bmRequestType, bRequest, wValue of a radio command
COMMAND_CHANGE_PROTOCOL = 0x87
IGNORED_AFTER_MODE_SWITCH = 10
#: what libsurvive sends a radio device at open: configure the radio, raw mode 0, switch protocol
RF_INIT = (bytes.fromhex("ff9610be5b325411cf8375538a086a5358d0b1"), bytes.fromhex("ff8706010000020000"),
           bytes.fromhex("ff8703000100"))  # fmt: skip
RF_RAW_MODE_1 = bytes.fromhex("ff8706010100020000")
#: libsurvive's cue that a receiver sees Lighthouse 2: this many pulses and no sync flash among them
LH2_AFTER_PULSES = 500
_M32 = 0xFFFFFFFF
_MAX_TIMES = 16


class Mode(IntEnum):
    RAW0 = 0
    RAW1 = 1
    RAW2 = 2


class LightError(ReportError):
    """Light data that does not decode (libsurvive's `read_light_data` fault codes)."""


@dataclass
class PacketItems:
    """What one radio packet carried."""

    imu: list[ImuSample] = field(default_factory=list)
    pulses: list[LightPulse] = field(default_factory=list)  # raw mode 0, by start time
    raw: list[Gen2Sync | Gen2Hit] = field(default_factory=list)  # raw mode 1
    problem: str | None = None  # why (part of) the packet was not read


def rf_packets(report: bytes) -> list[tuple[int, bytes]]:
    """(packet time, payload) of each packet of a report 0x23 or 0x24 (module docstring)."""
    count = {REPORT_RF: 1, REPORT_RF_X2: 2}.get(report[0] if report else -1)
    if count is None:
        raise ReportError(f"report id {report[:1].hex() or 'none'}: not a radio report (23, 24)")
    out = []
    for k in range(count):
        p = report[1 + k * PACKET_BYTES : 1 + (k + 1) * PACKET_BYTES]
        if len(p) < 3:
            raise ReportError(f"radio packet {k} of {len(p)} bytes: its header has 3")
        size = p[1] - 1
        if size < 0 or 3 + size > len(p):
            raise ReportError(f"radio packet {k} announces {p[1]} bytes, {len(p) - 2} there")
        out.append((p[0] << 8 | p[2], bytes(p[3 : 3 + size])))
    return out


def rf_setup(command: bytes) -> bytes:
    """The setup bytes of the SET_REPORT that carries a radio command."""
    return bytes([0x21, 0x09, 0xFF, 0x03, 0, 0, len(command) & 0xFF, len(command) >> 8])


def mode_switch(setup: bytes, data: bytes) -> Mode | None:
    """The raw mode a control request sets (libsurvive's `is_mode_switch_rf`), None if it sets none."""
    if len(setup) < 8 or len(data) < 8:
        return None
    if (setup[0], setup[1], setup[2] | setup[3] << 8) != SET_REPORT_RF:
        return None
    if data[1] != COMMAND_CHANGE_PROTOCOL or data[2] < 6:
        return None
    return Mode.RAW0 if data[4] == 0 else Mode.RAW2 if data[7] == 1 else Mode.RAW1


def _imu(time16: int, payload: bytes, k: int, out: PacketItems) -> int:
    if len(payload) - k < 13:
        raise ReportError(f"IMU sample at {k}: {len(payload) - k} byte(s), it needs 13")
    v = [int.from_bytes(payload[k + 1 + 2 * i : k + 3 + 2 * i], "little", signed=True) for i in range(6)]
    out.imu.append(ImuSample((v[0], v[1], v[2]), (v[3], v[4], v[5]), (time16 << 16 | payload[k] << 8) & _M32, -1))
    return k + 13


def _input(flags: int, payload: bytes, k: int) -> int:
    """The offset after an input event's data (its flags byte already read)."""
    if flags & 0x07:
        n = (flags & 1) + (flags >> 2 & 1) + 4 * (flags >> 1 & 1)
    else:
        if k >= len(payload) or payload[k] != 0xA1:
            raise ReportError(f"input event of an unknown kind at {k}")
        k, n = k + 1, 7
    if len(payload) - k < n:
        raise ReportError(f"input event at {k} needs {n} bytes, {len(payload) - k} there")
    return k + n


def _event_v1(time16: int, payload: bytes, k: int, out: PacketItems) -> int:
    """libsurvive's `read_event`: the offset where light data start."""
    while k < len(payload) and payload[k] & 0xE0 == 0xE0:
        if payload[k] == 0xE2:
            return len(payload)  # a heartbeat
        flags, k = payload[k], k + 1
        if flags & 0x10:
            k = _input(flags, payload, k)
        elif flags & 0x06:
            raise ReportError(f"status event {flags:02x} of an unknown kind")
        elif flags & 0x01:
            k += 1  # the battery byte; another event may follow (its IMU flag is the one read)
            continue
        if flags & 0x08:
            k = _imu(time16, payload, k, out)
        break
    return k


def _near(t: int, reference: int) -> int:
    """A time whose top byte came from the packet time, moved by 2^24 to within 2^23 of the
    reference (the last IMU time)."""
    if t > reference and t - reference > 1 << 23:
        return (t - (1 << 24)) & _M32
    if reference > t and reference - t > 1 << 23:
        return (t + (1 << 24)) & _M32
    return t


def light_raw0(time16: int, light: bytes, reference: int) -> list[LightPulse]:
    """The pulses of raw-mode-0 light data (module docstring; libsurvive's `read_light_data`), in
    the order to handle them (by start time)."""
    n = len(light)
    if n <= 3:
        return []
    ev = n - 4
    last = _near((time16 >> 8) << 24 | light[ev + 3] << 16 | light[ev + 2] << 8 | light[ev + 1], reference)
    times = [0] * _MAX_TIMES
    times[0], ti = last, 0
    while ti >> 1 < ev:
        delta, start, complete = 0, ev, False
        while True:
            b = light[ev]
            delta = (delta << 7 | b & 0x7F) & _M32
            ev -= 1
            if b & 0x80:
                complete = True
                break
            if ti >> 1 > ev:
                ev = start
                break
        if not complete:
            break
        if ti + 1 >= _MAX_TIMES:
            raise LightError("more than 15 edge times")
        last = (last - delta) & _M32
        ti += 1
        times[ti] = last
    if ti % 2 == 0 and ti > 0:  # an odd edge read too many: its bytes belong to the sensors
        ti -= 1
        ev += 1
        while ev < n and not light[ev] & 0x80:
            ev += 1
    if ti == 0:
        return []
    ids = ev - (ti >> 1) if ev + 1 > (ti >> 1) + 1 else 0
    count = (ti + 1) >> 1
    sensors = [(light[ids + i] >> 3 & 0x1F, light[ids + i] & 7) for i in range(count)]
    order, pulses, t = [0] * _MAX_TIMES, [], -1
    for i, (sensor, edges) in enumerate(sensors):
        t += 1
        while t < _MAX_TIMES and times[t] == 0:
            t += 1
        if t >= _MAX_TIMES:
            raise LightError("a pulse without its end time")
        s = t + edges + 1
        if s >= _MAX_TIMES:
            raise LightError(f"a pulse starts {edges + 1} edges before the last")
        if order[s]:
            raise LightError("two pulses share a start edge")
        order[s] = i + 1
        pulses.append(LightPulse(sensor, times[s], (times[t] - times[s]) & 0xFFFF))
        times[s] = 0
    by_start = [pulses[o - 1] for o in order if o]
    if any(p.length == 0 and p.timecode == 0 for p in by_start):
        raise LightError("an empty pulse")
    return by_start[::-1]


@dataclass
class Watchman:
    """One radio device's packet state (module docstring): its raw mode, the packets still to skip
    after a mode switch, and the wait for its light after a control request."""

    mode: Mode = Mode.RAW0
    ignore: int = 0
    without_light: int = 0  # libsurvive's timeWithoutFlag
    waited: int = 0  # libsurvive's packetsSeenWaitingForV2

    def control_request(self, setup: bytes, data: bytes) -> None:
        """A control request the host sent to the device (a capture's, or the live driver's own)."""
        self.without_light = 1
        mode = mode_switch(setup, data)
        if mode is not None:
            self.mode, self.ignore = mode, IGNORED_AFTER_MODE_SWITCH

    def packet(self, time16: int, payload: bytes, reference: int, v1: bool, lh2: bool) -> PacketItems:
        """One packet's items; `v1` the device's layout on Lighthouse 1 (module docstring),
        `lh2` the system is known to be Lighthouse 2; `reference` the last IMU time."""
        out = PacketItems()
        if self.ignore:
            self.ignore -= 1
            return out
        try:
            if v1 and not lh2:
                if self.mode == Mode.RAW0:
                    k = _event_v1(time16, payload, 0, out)
                    ref = out.imu[-1].timecode if out.imu else reference
                    out.pulses = light_raw0(time16, payload[k:], ref)
            else:
                self._v2(time16, payload, reference, lh2, out)
        except ReportError as e:
            out.problem = str(e)
        return out

    def _v2(self, time16: int, payload: bytes, reference: int, lh2: bool, out: PacketItems) -> None:
        if lh2 and self.mode != Mode.RAW1:
            if self.without_light == 0:
                self.without_light = 1  # libsurvive asks for raw mode 1 here
            return
        if not payload or payload[0] == 0xE2:
            return
        flags, k = payload[0], 1
        if flags & 0x80:
            k = _imu(time16, payload, k, out)
        if flags & 0x40:
            marker = payload[k] if k < len(payload) else None
            skip = {0x80: 1, 0x20: 1, 0x30: 2}.get(marker) if marker is not None else None
            if skip is None:
                raise ReportError(f"metadata marker {marker} of an unknown kind")
            k += 1 + skip
        light = bool(flags & 0x10)
        if flags & 0x20:
            try:
                if k >= len(payload):
                    raise ReportError("input flags missing")
                k = _input(payload[k], payload, k + 1)
            except ReportError as e:  # the light is not read; the wait below still counts it
                out.problem = str(e)
        if self.waited > 200:
            self.waited = self.without_light = 0
        if 0 < self.without_light < 20:
            self.waited += 1
            if light:
                self.without_light, light = 1, False
            else:
                self.without_light += 1
        if not light or out.problem:
            return
        ref = out.imu[-1].timecode if out.imu else reference
        if self.mode == Mode.RAW0:
            out.pulses = light_raw0(time16, payload[k:], ref)
        else:
            items = raw1_items(payload[k:])
            out.raw, out.problem = items.items, items.problem
