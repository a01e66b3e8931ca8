"""What a driver sees of the daemon: a `DeviceLink` to publish through, nothing of fusion.

A driver gets its `DeviceConfig`, the sensor table of the site (ids and type parameters; it needs
them to name the sensors its bytes belong to) and a link. It must never raise out of `run`: every
bad byte, line or disconnect is counted and reported through the link.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from typing import Any, Protocol

from lvmd.model import Observation
from lvmd.site import DeviceConfig, Site


class DeviceLink(Protocol):
    """The door from a driver to the bus (implemented by the daemon's supervisor)."""

    def observation(self, obs: Observation) -> None: ...
    def diag(self, event: str, **fields: Any) -> None: ...
    def connected(self, up: bool, reason: str = "") -> None: ...
    def count(self, counter: str, n: int = 1) -> None: ...


class Driver(ABC):
    """One device: open the transport, read, convert, publish; retry when the device is lost."""

    name: str = "?"
    #: Seconds between reconnection attempts; the device must be measuring within 2 s of its return.
    retry_interval_s: float = 0.5

    def __init__(self, device: DeviceConfig, site: Site, link: DeviceLink) -> None:
        self.device = device
        self.site = site
        self.link = link

    @abstractmethod
    def run(self, stop: threading.Event) -> None:
        """Run until `stop` is set; return only then."""
