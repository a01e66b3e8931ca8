"""OOTX: the slow data stream a Lighthouse base station sends one bit per sync (issue 31 item 1),
and the factory calibration in it. Read from libsurvive's src/ootx_decoder.c (4fb6d88).

Framing, bit by bit: a preamble of 17 zeros and a one; then 16-bit words, each followed by a sync
bit that must be 1 (a 0 there abandons the frame); the first word is the payload's length in bytes
(little-endian), then the payload (padded to an even length), then its CRC-32 (zlib's,
little-endian). Bits are written most significant first into each byte. A bit the receiver missed
(a skipped revolution) is given as -1: it leaves the bit unknown, and a frame with at most
`MAX_ERASURES` unknown bits is read if one setting of them makes its CRC right (libsurvive guesses
0 and loses the frame: a receiver that misses a sync every few seconds never reads one).

The payload, little-endian, half-precision floats (IEEE 754 binary16):
- Lighthouse 1 (protocol 6): fw u16, id u32, phase[2], tilt[2], unlock u8, hw u8, curve[2],
  accel i8[3], gibbous phase[2], gibbous magnitude[2], mode u8, faults u8;
- Lighthouse 2 (protocol 15): fw u16, id u32, phase[2], tilt[2], unlock u8, model u8, curve[2],
  accel i8[3], gibbous phase[2], gibbous magnitude[2], mode u8, faults u8, ogee phase[2],
  ogee magnitude[2], nonce u16. Its `mode & 0x7f` is the channel, numbered as the receiver's
  reports number it (0-15; libsurvive's `mode`).
The pair of each is per rotor/axis (LH1) or per plane (LH2).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

PREAMBLE_MASK = 0x3FFFF  # 17 zeros then a one
MAX_FRAME_BYTES = 64  # libsurvive's buffer: longer frames are not OOTX calibration


@dataclass(frozen=True)
class AxisCalibration:
    """One rotor's (LH1) or plane's (LH2) factory calibration, as the base station sends it."""

    phase: float
    tilt: float
    curve: float
    gibphase: float
    gibmag: float
    ogeephase: float = 0.0
    ogeemag: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in ("phase", "tilt", "curve", "gibphase", "gibmag",
                                                       "ogeephase", "ogeemag")}  # fmt: skip


@dataclass(frozen=True)
class BaseStationInfo:
    """A decoded OOTX payload."""

    gen: int
    id: int  # the base station's unique id (libsurvive prints it as %08x)
    fw_version: int
    axes: tuple[AxisCalibration, AxisCalibration]
    accel: tuple[int, int, int]  # the "up" vector, raw
    mode: int  # LH1: 0 = A, 1 = B, 2 = C; LH2: mode byte (channel in its low 7 bits)
    faults: int
    unlock_count: int

    @property
    def channel(self) -> int | None:
        """LH2: the channel (`mode & 0x7f`, the receiver's numbering); None for LH1."""
        return self.mode & 0x7F if self.gen == 2 else None


def _halves(raw: bytes) -> list[float]:
    return [float(v) for v in np.frombuffer(raw, "<f2")]


def parse_payload(payload: bytes) -> BaseStationInfo:
    """A payload (module docstring); its protocol is the low 6 bits of its first u16."""
    if len(payload) < 2:
        raise ValueError(f"OOTX payload of {len(payload)} bytes")
    fw = struct.unpack_from("<H", payload)[0]
    protocol = fw & 0x3F
    gen = 1 if protocol == 6 else 2 if protocol >= 7 else 0
    if gen == 0 or len(payload) < (33 if gen == 1 else 43):
        raise ValueError(f"OOTX payload of {len(payload)} bytes, protocol {protocol}: not a base station's calibration")
    bsid = struct.unpack_from("<I", payload, 2)[0]
    ph, tl, cv = _halves(payload[6:10]), _halves(payload[10:14]), _halves(payload[16:20])
    acc = struct.unpack_from("<3b", payload, 20)
    gp, gm = _halves(payload[23:27]), _halves(payload[27:31])
    op, om = (_halves(payload[33:37]), _halves(payload[37:41])) if gen == 2 else ([0.0, 0.0], [0.0, 0.0])
    a0, a1 = (AxisCalibration(ph[i], tl[i], cv[i], gp[i], gm[i], op[i], om[i]) for i in (0, 1))
    return BaseStationInfo(gen, bsid, fw, (a0, a1), acc, payload[31], payload[32], payload[14])


@dataclass
class OotxDecoder:
    """Feed it one bit per sync (0, 1 or -1 for a missed one); `packets` holds each payload whose
    CRC is right, `stats` what was seen (module docstring)."""

    packets: list[bytes] = field(default_factory=list)
    stats: dict[str, int] = field(default_factory=lambda: {"bits": 0, "preambles": 0, "bad_sync_bits": 0,
                                                            "bad_crcs": 0, "packets": 0})  # fmt: skip
    _recent: int = 0xFFFFFFFF
    _in_frame: bool = False
    _since_sync: int = 0
    _bits: list[int] = field(default_factory=list)

    def push(self, bit: int) -> bytes | None:
        """One bit; returns a payload when this bit completes a frame with a right CRC."""
        self.stats["bits"] += 1
        self._since_sync += 1
        if bit < 0:  # unknown: libsurvive's guess inside the preamble search
            bit = 1 if self._in_frame else int((self._recent & 0x1FFFF) == 0)
            known = False
        else:
            known = True
        self._recent = ((self._recent << 1) | bit) & 0xFFFFFFFF
        if (self._recent & PREAMBLE_MASK) == 1:
            self.stats["preambles"] += 1
            self._in_frame, self._since_sync, self._bits = True, 0, []
            return None
        if self._since_sync > 16:
            self._since_sync = 0
            if bit == 0:
                if self._in_frame:
                    self.stats["bad_sync_bits"] += 1
                self._in_frame, self._bits = False, []
            return None
        if not self._in_frame:
            return None
        self._bits.append(bit if known else -1)
        return self._frame()

    def _frame(self) -> bytes | None:
        if len(self._bits) % 8 or len(self._bits) < 16:
            return None
        data = _bytes(self._bits)
        length = data[0] | data[1] << 8
        padded = length + (length & 1)
        if 2 + padded + 4 > MAX_FRAME_BYTES:
            self._in_frame, self._bits = False, []
            return None
        if len(data) < 2 + padded + 4:
            return None
        bits, self._in_frame, self._bits = self._bits, False, []
        payload = _resolve(bits, length, padded)
        if payload is None:
            self.stats["bad_crcs"] += 1
            return None
        if any(b < 0 for b in bits):
            self.stats["erasures_resolved"] = self.stats.get("erasures_resolved", 0) + 1
        self.stats["packets"] += 1
        self.packets.append(payload)
        return payload


#: unknown bits a frame may have and still be read: each combination of their values is tried
#: against the CRC-32, whose chance to pass a wrong one is 2^-32 a try (2^-24 for all 256 here)
MAX_ERASURES = 8


def _bytes(bits: list[int]) -> bytes:
    return bytes(int("".join("1" if b > 0 else "0" for b in bits[k : k + 8]), 2) for k in range(0, len(bits), 8))


def _resolve(bits: list[int], length: int, padded: int) -> bytes | None:
    """The payload whose CRC is right, the frame's unknown bits (-1: missed revolutions) set to
    each of their combinations in turn (at most MAX_ERASURES of them; libsurvive sets them to 0
    and loses the frame); None if none passes."""
    unknown = [k for k, b in enumerate(bits) if b < 0]
    if len(unknown) > MAX_ERASURES:
        return None
    trial = list(bits)
    for combo in range(1 << len(unknown)):
        for j, k in enumerate(unknown):
            trial[k] = (combo >> j) & 1
        data = _bytes(trial)
        if (data[0] | data[1] << 8) != length:
            continue  # an unknown bit in the length: this guess is another frame
        payload = data[2 : 2 + length]
        if struct.unpack_from("<I", data, 2 + padded)[0] == zlib.crc32(payload):
            return payload
    return None
