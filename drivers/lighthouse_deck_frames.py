"""The Bitcraze Lighthouse deck's UART stream (issue 31 item 5): 230,400 Bd, both bitstream
versions, as bitcraze/lighthouse-fpga's readme documents them.

- Version 2 (Lighthouse 1 and 2): 12-byte frames, four little-endian 24-bit words:
  w0 = SID (bits 0-1) | nPoly (bits 2-7) | width (bits 8-23, 24 MHz ticks);
  w1 = sync offset (bits 0-16, 6 MHz ticks from the base station's sync, 0: none found) | 7 zero bits;
  w2 = beam word (bits 0-16, the raw data on the beam) | 7 zero bits;
  w3 = timestamp (24 MHz, 24 bits, shared by the sensors).
  nPoly is valid when its bit 5 is 0; then channel = nPoly >> 1 (0-based; the base station's
  configuration numbers it 1-16) and nPoly & 1 is the OOTX ("slow") bit of this revolution.
- Version 1 (Lighthouse 1 only): 7-byte frames: u32 = sensor (bits 29-31) | timestamp (bits 0-28,
  48 MHz), u16 width (48 MHz ticks), a zero byte.

Twice a second the deck sends a frame of all 0xFF bytes: the frame boundary. A frame whose zero
padding is not zero means the reader lost the boundary: it waits for the next all-ones frame
(everything until then is counted, nothing is guessed).
"""

from __future__ import annotations

from dataclasses import dataclass, field

BAUDRATE = 230_400
FRAME_BYTES = {1: 7, 2: 12}
SYNC_OFFSET_HZ = 6_000_000  # version 2's sync offsets
TIMESTAMP_HZ = {1: 48_000_000, 2: 24_000_000}


@dataclass(frozen=True)
class DeckPulse:
    sensor: int
    timestamp: int  # the deck's clock (TIMESTAMP_HZ), 24 bits (v2) or 29 bits (v1)
    width: int  # ticks of the same clock
    channel: int | None = None  # v2: the LH2 channel (0-15) the deck identified, None if none
    slow_bit: int | None = None  # v2: the revolution's OOTX bit
    sync_offset: int | None = None  # v2: 6 MHz ticks since the channel's sync, None if not found
    beam_word: int = 0  # v2


def _u24(b: bytes, k: int) -> int:
    return b[k] | b[k + 1] << 8 | b[k + 2] << 16


def parse_frame(frame: bytes, version: int = 2) -> DeckPulse | None:
    """One data frame (module docstring); None for a bad padding (the boundary is lost)."""
    if version == 1:
        if frame[6] != 0:
            return None
        w = int.from_bytes(frame[:4], "little")
        return DeckPulse(w >> 29, w & 0x1FFFFFFF, int.from_bytes(frame[4:6], "little"))
    w0, w1, w2, w3 = (_u24(frame, k) for k in (0, 3, 6, 9))
    if w1 >> 17 or w2 >> 17:
        return None
    npoly = (w0 >> 2) & 0x3F
    found = not npoly & 0x20
    offset = w1 & 0x1FFFF
    return DeckPulse(w0 & 3, w3, w0 >> 8, npoly >> 1 if found else None, npoly & 1 if found else None,
                     offset or None, w2 & 0x1FFFF)  # fmt: skip


@dataclass
class DeckFramer:
    """Bytes in (any chunking), pulses out; `counters` say what was skipped."""

    version: int = 2
    synced: bool = False
    _buf: bytearray = field(default_factory=bytearray)
    _ones: int = 0  # consecutive 0xFF bytes while looking for the boundary
    counters: dict[str, int] = field(default_factory=lambda: {"frames": 0, "sync_frames": 0, "bad_padding": 0,
                                                              "unsynced_bytes": 0})  # fmt: skip

    def feed(self, data: bytes) -> list[DeckPulse]:
        n = FRAME_BYTES[self.version]
        out: list[DeckPulse] = []
        for b in data:
            if self.synced:
                self._buf.append(b)
                if len(self._buf) < n:
                    continue
                frame, self._buf = bytes(self._buf), bytearray()
                if frame == b"\xff" * n:
                    self.counters["sync_frames"] += 1
                    continue
                pulse = parse_frame(frame, self.version)
                if pulse is None:
                    self.counters["bad_padding"] += 1
                    self.synced, self._ones = False, 0
                    continue
                self.counters["frames"] += 1
                out.append(pulse)
            else:
                self._ones = self._ones + 1 if b == 0xFF else 0
                self.counters["unsynced_bytes"] += 1
                if self._ones == n:
                    self.synced, self._buf = True, bytearray()
                    self.counters["sync_frames"] += 1
                    self.counters["unsynced_bytes"] -= n
        return out
