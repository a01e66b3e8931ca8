"""What a driver sees of the daemon: a `DeviceLink` to publish through, nothing of fusion.

A driver gets its `DeviceConfig`, the sensor table of the site (ids and type parameters; it needs
them to name the sensors its bytes belong to) and a link. It must never raise out of `run`: every
bad byte, line or disconnect is counted and reported through the link.
"""

from __future__ import annotations

import contextlib
import threading
from abc import ABC, abstractmethod
from typing import Any, Protocol

from drivers.io import LiveIO
from drivers.options import DEVICE_ID, Option, OptionError, resolve
from lvmd.model import Observation
from lvmd.site import DeviceConfig, Site

LIVE_IO = LiveIO()

#: Options several drivers share (drivers.options).
SENSOR = Option("sensor", str, DEVICE_ID, "the site sensor this device measures as")
OPTIONAL_TARGET = Option("target", str, None, "the target id its observations are of")


class DeviceLink(Protocol):
    """The door from a driver to the bus (implemented by the daemon's supervisor)."""

    def observation(self, obs: Observation) -> None: ...
    def diag(self, event: str, **fields: Any) -> None: ...
    def connected(self, up: bool, reason: str = "") -> None: ...
    def count(self, counter: str, n: int = 1) -> None: ...

    # optional: `io` (drivers.io.LiveIO, RecordingIO or ReplayIO); the live one when absent


class Driver(ABC):
    """One device: open the transport, run a session on it, and when the device is lost say why,
    close it and open it again every `retry_interval_s` (the loop every driver shares)."""

    name: str = "?"
    #: Seconds between reconnection attempts; the device must be measuring within 2 s of its return.
    retry_interval_s: float = 0.5
    #: A session that ran this long before its device was lost is followed by one attempt at once
    #: (a link reset is often over by then: a 1 kHz tracker lost 500 measurements to each wait);
    #: a shorter one waits `retry_interval_s` first, so a device that drops every connection at
    #: once is not reconnected in a tight loop.
    reconnect_at_once_after_s: float = 1.0
    #: Exceptions of `open` that mean "not there (yet)", and of `session` that mean "lost".
    open_errors: tuple[type[BaseException], ...] = (OSError, ValueError)
    lost_errors: tuple[type[BaseException], ...] = (OSError,)
    #: The diag event when the device cannot be opened.
    open_failed_event: str = "open_failed"
    #: The device clock: seconds per `t_device` unit (None: the device stamps nothing, observations
    #: keep host time), its counter's modulus, and whether the driver feeds the clock itself with
    #: (device time, arrival) pairs of its frames (when observations are reported long after the
    #: device time they carry, e.g. a rotary-laser revolution) instead of each observation's.
    clock_tick_s: float | None = None
    clock_wrap: int | None = None
    clock_fed_by_driver: bool = False
    #: The `[[device]]` options this driver reads (drivers.options), checked at site load.
    declared_options: tuple[Option, ...] = ()

    def __init__(self, device: DeviceConfig, site: Site, link: DeviceLink) -> None:
        self.device = device
        self.site = site
        self.link = link
        #: The device's options, typed and with their defaults (raises OptionError).
        self.opt = resolve(self.declared_options, device.options, device.id)
        #: Transports and the clock: live, recording, or replaying (drivers.io).
        self.io = getattr(link, "io", None) or LIVE_IO

    # --- options every driver reads the same way ------------------------------------------
    def sensor_option(self):
        """The site sensor named by the device's `sensor` option (default: the device id)."""
        sid = self.opt["sensor"]
        sensor = self.site.sensors.get(sid)
        if sensor is None:
            raise OptionError("sensor", f"{sid!r} is not a sensor of the site")
        return sensor

    def clock_sample(self, t_device: float, t_host_ns: int) -> None:
        """A (device time, host arrival) pair for the device clock model (`clock_fed_by_driver`)."""
        feed = getattr(self.link, "clock_sample", None)
        if feed is not None:
            feed(t_device, t_host_ns)

    # --- the connection loop ----------------------------------------------------------------
    @abstractmethod
    def open(self) -> Any:
        """Open the transport; raise one of `open_errors` when the device is not there."""

    @abstractmethod
    def session(self, handle: Any, stop: threading.Event) -> str:
        """Talk to the device until `stop` or until it is lost; return why it ended."""

    def close(self, handle: Any) -> None:
        handle.close()

    def run(self, stop: threading.Event) -> None:
        """Run until `stop` is set; return only then. Never raises for a device's behaviour."""
        last_error = None
        while not stop.is_set():
            try:
                handle = self.open()
            except self.open_errors as e:
                if stop.is_set():  # a replay that ran out, or a stop while opening
                    break
                if str(e) != last_error:
                    self.link.diag(
                        self.open_failed_event, device=self.device.id, transport=self.device.transport, error=str(e)
                    )
                    last_error = str(e)
                self.io.wait(stop, self.retry_interval_s)
                continue
            last_error = None
            reason = "stopped"
            began = self.io.monotonic()
            try:
                reason = self.session(handle, stop) or "stopped"
            except self.lost_errors as e:
                reason = f"device lost: {e}"
            finally:
                with contextlib.suppress(Exception):  # closing a dead device may fail in many ways
                    self.close(handle)
            self.link.connected(False, reason)
            if not stop.is_set() and self.io.monotonic() - began < self.reconnect_at_once_after_s:
                self.io.wait(stop, self.retry_interval_s)
