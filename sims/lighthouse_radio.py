"""A 2018 Vive Tracker paired to a Watchman dongle (28de:2101), seeing Lighthouse 2 base stations,
served over USB/IP (issue 31 items 2, 6): `lvmd sim --scenario lighthouse-radio`. The same tracker
and stations as sims/lighthouse_usb.py; only the USB face and the reports differ.

The dongle, as libsurvive's src/driver_vive.c and the captures of jdavidberger/libsurvive-extras-data
show one (this module is written from that description, not from lvmd's decoder):
- descriptors: one HID interface, one interrupt IN endpoint, 0x81;
- the paired device's configuration through it, GET_REPORT 0x10/0x11 as the tracker's own;
- radio commands, SET_REPORT 0x3ff: `ff 87 06 01 m 00 02 r 00` sets the light format, raw mode 0
  (m = 0, the default) or raw mode 1 (m = 1, r = 0); the others are acknowledged;
- reports 0x23 (one radio packet) and 0x24 (two), 29 bytes a packet: bits 24-31 of the device's
  48 MHz counter, the payload's length + 1, bits 16-23, then the payload: a flags byte (0x80 an IMU
  sample follows, 0x10 light follows). An IMU sample is bits 8-15 of its time, then i16 accel[3],
  i16 gyro[3]. Light in raw mode 0 is pulses, Lighthouse 1's way: a byte per pulse (photodiode
  number × 8 + the edges its pulse straddles: none here), the time differences between successive
  edges newest first as variable-length numbers (least significant 7 bits first, that byte
  flagged with bit 7), then the 24 low bits of the newest edge. Light in raw mode 1 is report
  0x28's item stream (a channel byte, 4-byte syncs and hits).
"""

from __future__ import annotations

import itertools
import struct
from collections.abc import Sequence

from sims.lighthouse_usb import TrackerGadget, TrackerSimulator, lighthouse_usb_scenario

PID_DONGLE = 0x2101
EP_RADIO = 0x81
PACKET = 29
PAYLOAD_MAX = PACKET - 3
PULSE_TICKS = 180  # a Lighthouse 2 sweep's pulse on a photodiode, as the captures show them
IMU_FLAG, LIGHT_FLAG = 0x80, 0x10


def _dongle_descriptors(vid: int) -> tuple[bytes, bytes]:
    device = struct.pack("<BBHBBBBHHHBBBB", 18, 1, 0x0200, 0, 0, 0, 64, vid, PID_DONGLE, 0x0100, 1, 2, 3, 1)
    body = struct.pack("<BBBBBBBBB", 9, 4, 0, 0, 1, 3, 0, 0, 0)
    body += struct.pack("<BBHBBBH", 9, 0x21, 0x0111, 0, 1, 0x22, 64)
    body += struct.pack("<BBBBHB", 7, 5, EP_RADIO, 3, 64, 1)
    return device, struct.pack("<BBHBBBBB", 9, 2, 9 + len(body), 1, 1, 0, 0x80, 250) + body


class DongleGadget(TrackerGadget):
    """The dongle's USB face (module docstring); `raw_mode` is raw mode 1."""

    def __init__(self, busid: str, busnum: int, devnum: int, config: dict) -> None:
        super().__init__(busid, busnum, devnum, config)
        device, configuration = _dongle_descriptors(int(config["device_vid"]))
        self.device_descriptor, self.configuration, self.interfaces = device, configuration, [(3, 0, 0)]

    def request(self, rtype: int, req: int, value: int, index: int, length: int, out: bytes) -> tuple[int, bytes]:
        if rtype == 0x21 and req == 9 and value == 0x03FF and out:  # a radio command
            self.requests.append(bytes(out))
            if len(out) >= 8 and out[1] == 0x87 and out[2] >= 6:
                self.raw_mode = out[4] == 1 and out[7] == 0
            return 0, b""
        return super().request(rtype, req, value, index, length, out)


def _vlq(n: int) -> bytes:
    """n as the light's variable-length number: least significant 7 bits first, flagged."""
    groups = [n & 0x7F]
    n >>= 7
    while n:
        groups.append(n & 0x7F)
        n >>= 7
    return bytes([groups[0] | 0x80, *groups[1:]])


def pulses_raw0(pulses: list[tuple[int, int]]) -> bytes:
    """Light data of raw mode 0 for pulses (photodiode number, start tick) of PULSE_TICKS each,
    in time order and not overlapping (module docstring)."""
    edges = []
    for _, start in pulses:
        edges += [start, start + PULSE_TICKS]
    newest_first = edges[::-1]
    deltas = [(a - b) & 0xFFFFFFFF for a, b in itertools.pairwise(newest_first)]
    sensors = bytes((n & 0x1F) << 3 for n, _ in reversed(pulses))
    return sensors + b"".join(_vlq(d) for d in reversed(deltas)) + (newest_first[0] & 0xFFFFFF).to_bytes(3, "little")


class RadioSimulator(TrackerSimulator):
    """The tracker's reports as the dongle hands them over (module docstring)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._packets: list[bytes] = []
        self.stats.update({"radio_reports": 0, "raw0_pulses": 0})

    def _packet(self, tick: int, payload: bytes) -> None:
        self._packets.append(bytes([tick >> 24 & 0xFF, len(payload) + 1, tick >> 16 & 0xFF]) + payload)

    def _flush(self) -> None:
        while self._packets:
            two, self._packets = self._packets[:2], self._packets[2:]
            rid = 0x24 if len(two) == 2 else 0x23
            self.server.push(self.gadget, EP_RADIO, bytes([rid]) + b"".join(p.ljust(PACKET, b"\0") for p in two))
            self.stats["radio_reports"] += 1

    def emit_imu(self, t: float, samples: list[bytes]) -> None:
        accel_gyro, tick = samples[0][:12], int(self.ticks(t)) & 0xFFFFFFFF
        self._packet(tick, bytes([IMU_FLAG, tick >> 8 & 0xFF]) + accel_gyro)
        self.stats["imu_reports"] += 1
        self._flush()

    def emit_light(self, due: list[tuple[float, int, bytes]]) -> None:
        if self.gadget.raw_mode:
            self._raw1(due)
        else:
            self._raw0(due)
        self._flush()

    def _raw1(self, due: list[tuple[float, int, bytes]]) -> None:
        payload, channel = bytearray([LIGHT_FLAG]), None
        for t, ch, item in due:
            need = len(item) + (ch != channel)
            if len(payload) + need > PAYLOAD_MAX:
                self._packet(int(self.ticks(t)) & 0xFFFFFFFF, bytes(payload))
                payload, channel = bytearray([LIGHT_FLAG]), None
            if ch != channel:
                payload.append(ch << 4 | 1)
                channel = ch
            payload += item
        if len(payload) > 1:
            self._packet(int(self.ticks(due[-1][0])) & 0xFFFFFFFF, bytes(payload))

    def _raw0(self, due: list[tuple[float, int, bytes]]) -> None:
        """Hits as pulses (a sync is not a pulse in raw mode 0: the receiver sees no flash)."""
        hits = []
        for t, _, item in due:
            (w,) = struct.unpack("<I", item)
            if w & 2:
                hits.append((w >> 27, round(self.ticks(t)) & 0xFFFFFFFF))
        hits.sort(key=lambda h: h[1])
        kept = [h for k, h in enumerate(hits) if k == 0 or h[1] - hits[k - 1][1] > PULSE_TICKS]
        group: list[tuple[int, int]] = []
        for h in kept:
            if group and 1 + len(pulses_raw0([*group, h])) > PAYLOAD_MAX:
                self._send_raw0(group)
                group = []
            group.append(h)
        if group:
            self._send_raw0(group)

    def _send_raw0(self, group: list[tuple[int, int]]) -> None:
        end = (group[-1][1] + PULSE_TICKS) & 0xFFFFFFFF
        self._packet(end, bytes([LIGHT_FLAG]) + pulses_raw0(group))
        self.stats["raw0_pulses"] += len(group)


def lighthouse_radio_scenario(endpoint: str, seed: int = 7, unplug: Sequence[tuple[float, float]] = ()):
    """`lvmd sim --scenario lighthouse-radio`: lighthouse-usb's tracker and stations, the tracker
    paired to a Watchman dongle."""
    return lighthouse_usb_scenario(endpoint, seed, unplug, DongleGadget, RadioSimulator, "VIVE Tracker Pro MV")
