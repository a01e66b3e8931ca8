"""A Lighthouse receiver's light reports (issue 31 item 2), as libsurvive parses them
(src/driver_vive.c, `survive_data_cb_locked`):

- Lighthouse 1, report `0x25` on the tracker's light-capture endpoint: 64 bytes, the report id
  then nine entries of 7 bytes, each `u8 sensor, u16 length, u32 timecode` little-endian, a pulse of
  light on one photodiode: its rising edge in the device's 48 MHz counter and its width in ticks.
  A sensor id above 0xFD marks an empty entry.
- Lighthouse 2, report `0x28` ("raw mode 1", `parse_and_process_raw1_lightcap`) on the same
  endpoint: the id, a length byte, then that many bytes of a stream of items. A byte with bit 0 set
  names the channel of the items after it (`cccc ?F?C`: channel in bits 4-7, bit 2 two base stations
  on one channel; bits 1 and 3 set: a format nobody has documented, the rest of the report is
  skipped). Otherwise a little-endian u32: bit 1 clear, a sync (the rotor's revolution start: bits
  2-25 the 24-bit 48 MHz time, bit 26 its OOTX bit, bit 27 a flag libsurvive calls `gen`); bit 1 set,
  a hit (bits 3-26 the 24-bit time, bit 2 half a tick more, bits 27-31 the photodiode as the device
  numbers it before its configuration's `channelMap`). The receiver has decoded the channel from
  the base station's LFSR-modulated light itself: nothing here sees the code.
- Lighthouse 1, report `0x21` on the first-generation tracker's (28de:2022) light endpoint: the id
  then seven entries of 8 bytes, `u16 sensor, u16 length, u32 timecode` little-endian, the same
  pulses as `0x25` (libsurvive's `USB_IF_TRACKER0_LIGHTCAP`); a sensor above 0xFD is empty.
- the IMU report `0x20` on endpoint 1: three samples of 17 bytes, each `i16 accel[3], i16 gyro[3],
  u32 timecode, u8 sequence` little-endian (the timecode is the 32-bit counter the 24-bit light
  times are extended with).

The pulses are raw: which are sync flashes and which are sweeps, and which base station sent
them, is the Lighthouse 1 model's to say (book ch. 2's rotary laser; libsurvive's `C` lines are
these pulses, its `A` lines the angles).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

REPORT_LIGHTCAP_LH1 = 0x25
_ENTRY = struct.Struct("<BHI")
ENTRIES_LH1 = 9
EMPTY_SENSOR = 0xFD  # a sensor id above this is an empty entry


REPORT_LIGHTCAP_USB_V1 = 0x21
_ENTRY_USB_V1 = struct.Struct("<HHI")
ENTRIES_USB_V1 = 7

REPORT_LIGHTCAP_RAW1 = 0x28
REPORT_LIGHTCAP_V2 = 0x27  # Lighthouse 2 light in the receiver's default mode: the cue to switch to raw mode 1
REPORT_IMU = 0x20
_IMU = struct.Struct("<6hIB")
NO_CHANNEL = -1


class ReportError(ValueError):
    """A light report whose id or length is not the format's."""


@dataclass(frozen=True)
class LightPulse:
    sensor: int  # the photodiode, as the device numbers it (its configuration's modelPoints index)
    timecode: int  # the rising edge, the device's 48 MHz counter (32 bits, wraps every 89.5 s)
    length: int  # the pulse's width, ticks of 48 MHz


def lightcap_lh1(report: bytes) -> list[LightPulse]:
    """The pulses of one Lighthouse 1 light report (module docstring), empty entries left out."""
    if not report or report[0] != REPORT_LIGHTCAP_LH1:
        raise ReportError(f"report id {report[:1].hex() or 'none'}: not a Lighthouse 1 light report (25)")
    if len(report) < 1 + _ENTRY.size:
        raise ReportError(f"light report of {len(report)} bytes: one entry needs {1 + _ENTRY.size}")
    out = []
    for k in range(min(ENTRIES_LH1, (len(report) - 1) // _ENTRY.size)):
        sensor, length, timecode = _ENTRY.unpack_from(report, 1 + k * _ENTRY.size)
        if sensor <= EMPTY_SENSOR:
            out.append(LightPulse(sensor, timecode, length))
    return out


def lightcap_usb_v1(report: bytes) -> list[LightPulse]:
    """The pulses of a first-generation tracker's light report `0x21` (module docstring)."""
    if not report or report[0] != REPORT_LIGHTCAP_USB_V1:
        raise ReportError(f"report id {report[:1].hex() or 'none'}: not a tracker light report (21)")
    out = []
    for k in range(min(ENTRIES_USB_V1, (len(report) - 1) // _ENTRY_USB_V1.size)):
        sensor, length, timecode = _ENTRY_USB_V1.unpack_from(report, 1 + k * _ENTRY_USB_V1.size)
        if sensor & 0xFF <= EMPTY_SENSOR:  # libsurvive keeps the low byte of the u16
            out.append(LightPulse(sensor & 0xFF, timecode, length))
    return out


@dataclass(frozen=True)
class Gen2Sync:
    channel: int
    time24: int  # 48 MHz ticks, 24 bits
    ootx: int  # the OOTX bit this revolution carries
    gen: int  # bit 27 (libsurvive passes it on as `gen`; its meaning is not documented)


@dataclass(frozen=True)
class Gen2Hit:
    channel: int
    sensor: int  # the photodiode as the device numbers it (before channelMap)
    time24: int
    half_tick: bool  # the hit was half a 48 MHz tick after time24 (96 MHz resolution)


@dataclass(frozen=True)
class RawItems:
    items: list[Gen2Sync | Gen2Hit]
    problem: str | None = None  # why the rest of the report was not read


def lightcap_raw1(report: bytes) -> RawItems:
    """The syncs and hits of one Lighthouse 2 raw-mode-1 report (module docstring)."""
    if not report or report[0] != REPORT_LIGHTCAP_RAW1:
        raise ReportError(f"report id {report[:1].hex() or 'none'}: not a Lighthouse 2 raw report (28)")
    if len(report) < 2:
        raise ReportError("Lighthouse 2 raw report without its length byte")
    return raw1_items(report[2 : 2 + report[1]])


def raw1_items(packet: bytes) -> RawItems:
    """The raw-mode-1 item stream (module docstring) of a report `0x28` or of a Watchman packet
    (lighthouse_watchman)."""
    items: list[Gen2Sync | Gen2Hit] = []
    channel, k = NO_CHANNEL, 0
    while k < len(packet):
        b = packet[k]
        if b & 1:
            if b & 0x0A:
                return RawItems(items, f"undocumented item byte {b:02x} at {k}")
            channel, k = b >> 4, k + 1
            continue
        if k + 4 > len(packet):
            return RawItems(items, f"{len(packet) - k} byte(s) left at {k}, an item needs 4")
        if channel == NO_CHANNEL:
            return RawItems(items, f"an item at {k} before any channel byte")
        (w,) = struct.unpack_from("<I", packet, k)
        if w & 2:
            items.append(Gen2Hit(channel, w >> 27, (w >> 3) & 0xFFFFFF, bool(w & 4)))
        else:
            items.append(Gen2Sync(channel, (w >> 2) & 0xFFFFFF, (w >> 26) & 1, (w >> 27) & 1))
        k += 4
    return RawItems(items)


@dataclass(frozen=True)
class ImuSample:
    accel: tuple[int, int, int]  # raw counts, device frame (the configuration's acc_scale/acc_bias apply)
    gyro: tuple[int, int, int]
    timecode: int  # the device's 48 MHz counter, 32 bits
    sequence: int  # u8; a sample repeated across reports keeps its number


def imu_samples(report: bytes) -> list[ImuSample]:
    """The three IMU samples of a report `0x20` (module docstring)."""
    if not report or report[0] != REPORT_IMU:
        raise ReportError(f"report id {report[:1].hex() or 'none'}: not an IMU report (20)")
    out = []
    for k in range(min(3, (len(report) - 1) // _IMU.size)):
        v = _IMU.unpack_from(report, 1 + k * _IMU.size)
        out.append(ImuSample(v[0:3], v[3:6], v[6], v[7]))
    return out
