"""The PixArt IR tracking sensor's blob formats (the Wii Remote's camera; anchors.md §4.2, after
cwiid `process.c` and wiibrew): up to 4 blobs on a 1024×768 grid (8× the 128×96 sensor), a blob
absent when its first byte is 0xFF.

- basic (10 bytes, 2 blobs per 5 bytes): X1lo, Y1lo, [Y1hi:2 X1hi:2 Y2hi:2 X2hi:2], X2lo, Y2lo
- extended (12 bytes, 3 per blob): Xlo, Ylo, [Yhi:2 Xhi:2 size:4]
- full (36 bytes, 9 per blob): the 3 extended bytes, Xmin, Ymin, Xmax, Ymax (7 bits each), 0,
  intensity (layout after wiibrew, not cross-checked)
"""

from __future__ import annotations

from dataclasses import dataclass

WIDTH, HEIGHT = 1024, 768


@dataclass
class Blob:
    slot: int
    x: int
    y: int
    size: int | None = None
    intensity: int | None = None


def _valid(b: Blob) -> bool:
    return 0 <= b.x < WIDTH and 0 <= b.y < HEIGHT


def decode_basic(data: bytes) -> list[Blob]:
    if len(data) != 10:
        raise ValueError(f"basic IR block of {len(data)} bytes, expected 10")
    out = []
    for pair in range(2):
        b = data[5 * pair : 5 * pair + 5]
        if b[0] != 0xFF or b[1] != 0xFF:
            out.append(Blob(2 * pair, ((b[2] & 0x30) << 4) | b[0], ((b[2] & 0xC0) << 2) | b[1]))
        if b[3] != 0xFF or b[4] != 0xFF:
            out.append(Blob(2 * pair + 1, ((b[2] & 0x03) << 8) | b[3], ((b[2] & 0x0C) << 6) | b[4]))
    return [b for b in out if _valid(b)]


def decode_extended(data: bytes) -> list[Blob]:
    if len(data) != 12:
        raise ValueError(f"extended IR block of {len(data)} bytes, expected 12")
    out = []
    for k in range(4):
        b0, b1, b2 = data[3 * k : 3 * k + 3]
        if b0 == 0xFF and b1 == 0xFF and b2 == 0xFF:
            continue
        out.append(Blob(k, ((b2 & 0x30) << 4) | b0, ((b2 & 0xC0) << 2) | b1, b2 & 0x0F))
    return [b for b in out if _valid(b)]


def decode_full(data: bytes) -> list[Blob]:
    if len(data) != 36:
        raise ValueError(f"full IR block of {len(data)} bytes, expected 36")
    out = []
    for k in range(4):
        b = data[9 * k : 9 * k + 9]
        if b[0] == 0xFF and b[1] == 0xFF and b[2] == 0xFF:
            continue
        out.append(Blob(k, ((b[2] & 0x30) << 4) | b[0], ((b[2] & 0xC0) << 2) | b[1], b[2] & 0x0F, b[8]))
    return [b for b in out if _valid(b)]
