"""A PixArt IR sensor module read over I2C by a microcontroller and forwarded over USB-CDC serial.

The I2C side is the module's (anchors.md §4.2: address 0x58; init 0x30←0x01, 0x30←0x08,
0x06←0x90, 0x08←0xC0, 0x1A←0x40, 0x33←0x33; 16 bytes read after writing 0x36, extended-format
blobs). The serial framing is ours (docs/protocols/pixart-serial.md):

    A5 5A | seq u8 | t_us u32 LE (MCU clock) | 12 bytes: 4 blobs, extended format | CRC-8

CRC-8 is polynomial 0x07, initial value 0, over seq … blobs. The host may send `I\\r\\n`; the MCU
runs the I2C initialisation again and answers `OK\\r\\n`. Blobs → `angles` observations as the
Wii Remote driver makes them.
"""

from __future__ import annotations

import threading

from drivers.pixart import decode_extended
from drivers.transport import open_serial, read_available
from drivers.wiimote import WiimoteDriver

SYNC = b"\xa5\x5a"
FRAME_LEN = 20


def crc8(data: bytes) -> int:
    crc = 0
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


class FrameFramer:
    """Finds A5 5A frames; a bad CRC drops the sync bytes and searches again. Bounded buffer."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.bad_crc = 0
        self.garbage = 0

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        self._buf += data
        out = []
        while True:
            i = self._buf.find(SYNC)
            if i < 0:
                keep = 1 if self._buf.endswith(SYNC[:1]) else 0
                self.garbage += len(self._buf) - keep
                del self._buf[: len(self._buf) - keep]
                break
            if i:
                self.garbage += i
                del self._buf[:i]
            if len(self._buf) < FRAME_LEN:
                break
            frame = bytes(self._buf[:FRAME_LEN])
            if crc8(frame[2:19]) != frame[19]:
                self.bad_crc += 1
                del self._buf[:2]
                continue
            del self._buf[:FRAME_LEN]
            out.append((frame[2], int.from_bytes(frame[3:7], "little"), frame[7:19]))
        return out


class PixartSerialDriver(WiimoteDriver):
    name = "pixart-serial"
    clock_tick_s = 1e-6  # t_us: the MCU clock, µs (u32)
    clock_wrap = 1 << 32
    SILENCE_S = 1.0

    open_failed_event = "open_failed"

    def open(self):
        return self.io.open("serial", open_serial, self.device.transport, baudrate=115200)

    def session(self, port, stop: threading.Event) -> str:
        framer = FrameFramer()
        up, last_frame, seq = False, self.io.monotonic(), None
        port.write(b"I\r\n")
        while not stop.is_set():
            data = read_available(port)
            now = self.io.monotonic()
            if not data:
                if now - last_frame > self.SILENCE_S:
                    return f"no frames for {self.SILENCE_S} s"
                continue
            before = (framer.bad_crc, framer.garbage)
            for s, t_us, blobs in framer.feed(data):
                last_frame = now
                if not up:
                    self.link.connected(True)
                    up = True
                if seq is not None and s != (seq + 1) % 256:
                    self.link.count("lost_frames", (s - seq - 1) % 256)
                seq = s
                for o in self.observations(decode_extended(blobs), self.io.now_ns()):
                    o.t_device = t_us
                    self.link.observation(o)
            if framer.bad_crc > before[0]:
                self.link.count("bad_crc", framer.bad_crc - before[0])
            if framer.garbage > before[1]:
                self.link.count("garbage", framer.garbage - before[1])
        return "stopped"
