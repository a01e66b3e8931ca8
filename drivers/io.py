"""A driver's view of time and transports: live, recorded, or replayed from a recording.

Every driver opens its transport and reads the clock through `Driver.io`, so one driver code path
serves three uses:

- `LiveIO` (here): the OS transports and the wall clock (the daemon).
- `drivers.recording.RecordingIO`: the same, and every exchange written to a `lvm.rec/2` file.
- `drivers.replay.ReplayIO`: no device; the recorded input at its recorded times, a virtual clock.

Transport kinds: "serial" (pyserial-like: read, write, in_waiting, close), "can" (python-can-like:
recv, send, shutdown) and "hid" (read(timeout) -> report or None, write, close).

`LiveIO.reactor`: the node's `drivers.reactor.Reactor` when the daemon runs one; a driver may hand
a transport with a file descriptor to it for its steady stream. None (the recorder, a replay, a
driver run alone): every driver reads in its own thread.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.reactor import Reactor


class LiveIO:
    """The real clock and the real transports."""

    #: The node's shared reader of streams (drivers.reactor), or None: a thread per device.
    reactor: Reactor | None = None

    def __init__(self, reactor: Reactor | None = None) -> None:
        self.reactor = reactor

    def now_ns(self) -> int:
        return time.time_ns()

    def monotonic(self) -> float:
        return time.monotonic()

    def wait(self, stop: threading.Event, seconds: float) -> bool:
        return stop.wait(seconds)

    def open(self, kind: str, opener: Callable[..., Any], url: str, **kw: Any) -> Any:
        return opener(url, **kw)
