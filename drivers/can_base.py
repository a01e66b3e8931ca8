"""The loop every CAN driver shares: open a python-can bus from the device's URL, feed frames to
`handle`, reopen when the bus fails or falls silent for `silence_s`."""

from __future__ import annotations

import threading

import can

from drivers.base import Driver
from drivers.transport import open_can


class CanDriver(Driver):
    silence_s: float = 1.0
    open_errors = (can.CanError, OSError, ValueError)
    lost_errors = (can.CanError, OSError)

    def handle(self, msg: can.Message, t_ns: int) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def on_open(self, bus) -> None:
        """Hook after the bus is open (e.g. send NMT start)."""

    def open(self):
        return self.io.open("can", open_can, self.device.transport)

    def close(self, bus) -> None:
        bus.shutdown()

    def session(self, bus, stop: threading.Event) -> str:
        up = False
        last_frame = self.io.monotonic()
        self.on_open(bus)
        while not stop.is_set():
            msg = bus.recv(timeout=0.1)
            now = self.io.monotonic()
            if msg is None:
                if now - last_frame > self.silence_s:
                    return f"no frames for {self.silence_s:.1f} s"
                continue
            last_frame = now
            if not up:
                self.link.connected(True)
                up = True
            self.link.count("frames")
            try:
                self.handle(msg, self.io.now_ns())
            except (ValueError, IndexError, OverflowError) as e:
                self.link.count("bad_frames")
                self.link.diag(
                    "bad_frame",
                    device=self.device.id,
                    can_id=msg.arbitration_id,
                    data=bytes(msg.data).hex(),
                    error=str(e),
                )
        return "stopped"
