"""A Lighthouse receiver's light reports (issue 31 item 2), as libsurvive parses them
(src/driver_vive.c, `survive_data_cb_locked`):

- Lighthouse 1, report `0x25` on the tracker's light-capture endpoint: 64 bytes, the report id
  then nine entries of 7 bytes, each `u8 sensor, u16 length, u32 timecode` little-endian, a pulse of
  light on one photodiode: its rising edge in the device's 48 MHz counter and its width in ticks.
  A sensor id above 0xFD marks an empty entry.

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
