"""The loop every CAN driver shares: open a python-can bus from the device's URL, feed frames to
`handle`, reopen when the bus fails or falls silent for `silence_s`."""

from __future__ import annotations

import threading
import time

import can

from drivers.base import Driver
from drivers.transport import open_can


class CanDriver(Driver):
    silence_s: float = 1.0

    def handle(self, msg: can.Message, t_ns: int) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def on_open(self, bus) -> None:
        """Hook after the bus is open (e.g. send NMT start)."""

    def run(self, stop: threading.Event) -> None:
        url = self.device.transport
        last_error = None
        while not stop.is_set():
            try:
                bus = open_can(url)
            except (can.CanError, OSError, ValueError) as e:
                if str(e) != last_error:
                    self.link.diag("open_failed", device=self.device.id, transport=url, error=str(e))
                    last_error = str(e)
                stop.wait(self.retry_interval_s)
                continue
            last_error = None
            reason = "stopped"
            up = False
            last_frame = time.monotonic()
            try:
                self.on_open(bus)
                while not stop.is_set():
                    msg = bus.recv(timeout=0.1)
                    now = time.monotonic()
                    if msg is None:
                        if now - last_frame > self.silence_s:
                            reason = f"no frames for {self.silence_s:.1f} s"
                            break
                        continue
                    last_frame = now
                    if not up:
                        self.link.connected(True)
                        up = True
                    self.link.count("frames")
                    try:
                        self.handle(msg, time.time_ns())
                    except (ValueError, IndexError, OverflowError) as e:
                        self.link.count("bad_frames")
                        self.link.diag("bad_frame", device=self.device.id, can_id=msg.arbitration_id,
                                       data=bytes(msg.data).hex(), error=str(e))
            except (can.CanError, OSError) as e:
                reason = f"bus error: {e}"
            finally:
                try:
                    bus.shutdown()
                except Exception:  # noqa: BLE001
                    pass
            self.link.connected(False, reason)
            if not stop.is_set():
                stop.wait(self.retry_interval_s)
