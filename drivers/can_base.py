"""The loop every CAN driver shares: open a python-can bus from the device's URL, feed frames to
`handle`, reopen when the bus fails or falls silent for `silence_s`."""

from __future__ import annotations

import threading
from typing import Any

import can
import numpy as np

from drivers.base import Driver
from drivers.transport import open_can
from lvmd.model import UNSTAMPED, Observation
from lvmd.site import SensorConfig


class CanDriver(Driver):
    #: A driver that publishes `tilt` sets these (publish_tilt): its sensor and the target it is on.
    sensor: SensorConfig
    target: str | None = None
    silence_s: float = 1.0
    open_errors = (can.CanError, OSError, ValueError)
    lost_errors = (can.CanError, OSError)

    def handle(self, msg: can.Message, t_ns: int) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def on_open(self, bus) -> None:
        """Hook after the bus is open (e.g. send NMT start)."""

    def publish_tilt(
        self,
        msg: can.Message,
        t_ns: int,
        roll: float,
        pitch: float,
        cov: np.ndarray,
        raw: dict[str, Any],
        flags: list[str] | None = None,
    ) -> None:
        """One `tilt` observation of this device's sensor (the inclinometers' common form): the
        interface's frame time stamp is the device time (docs/protocols/can-tilt.md)."""
        self.link.observation(
            Observation(
                self.site.name,
                self.sensor.id,
                self.target,
                t_ns,
                UNSTAMPED,
                "tilt",
                {"roll": roll, "pitch": pitch},
                cov,
                {**raw, "device": self.device.id},
                t_device=msg.timestamp,
                t_host_ns=t_ns,
                flags=flags or [],
            )
        )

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
