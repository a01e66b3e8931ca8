"""A PixArt module behind a microcontroller on a USB-CDC serial line (a pty): the camera model of
sims/wiimote.py, framed as docs/protocols/pixart-serial.md says, with its own CRC-8 (table-driven)."""

from __future__ import annotations

from sims.transport import idle
from sims.wiimote import WiimoteCamera, pack_extended


def _table() -> list[int]:
    t = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x07) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        t.append(c)
    return t


_T = _table()


def crc8(data: bytes) -> int:
    c = 0
    for b in data:
        c = _T[c ^ b]
    return c


class PixartSerialSimulator:
    def __init__(self, cam: WiimoteCamera, port, corrupt: float = 0.0) -> None:
        self.cam, self.port, self.corrupt = cam, port, corrupt
        self.bus = None
        self.stats = {"frames": 0}
        self._seq = 0

    def frame(self, t: float) -> bytes:
        body = bytes([self._seq]) + int(t * 1e6).to_bytes(4, "little") + pack_extended(self.cam.blobs(t))
        self._seq = (self._seq + 1) % 256
        crc = crc8(body)
        if self.cam.rng.random() < self.corrupt:
            crc ^= 0x55
        return b"\xa5\x5a" + body + bytes([crc])

    def run(self, stop, duration_s: float | None = None, site: str = "cams") -> None:
        import time as _time

        self.port.plug()
        t0 = _time.monotonic()
        next_t = self.cam.phase
        while not stop.is_set():
            t = _time.monotonic() - t0
            if duration_s is not None and t >= duration_s:
                break
            for cmd in self.port.read_commands():
                if cmd.strip().upper() == "I":
                    self.port.write(b"OK\r\n")
            if t >= next_t:
                self.port.write(self.frame(t))
                self.stats["frames"] += 1
                next_t += 1.0 / self.cam.rate_hz
            idle(stop, [self.port], next_t - (_time.monotonic() - t0))  # a command wakes it at once
        self.port.unplug()
