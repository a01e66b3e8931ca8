"""A driver's view of time and transports: live, recorded, or replayed from a recording.

Every driver opens its transport and reads the clock through `Driver.io`, so one driver code path
serves three uses:

- `LiveIO` (here): the OS transports and the wall clock (the daemon).
- `drivers.recording.RecordingIO`: the same, and every exchange written to a `lvm.rec/2` file.
- `drivers.replay.ReplayIO`: no device; the recorded input at its recorded times, a virtual clock.

Transport kinds: "serial" (pyserial-like: read, write, in_waiting, close), "can" (python-can-like:
recv, send, shutdown) and "hid" (read(timeout) -> report or None, write, close).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any


class LiveIO:
    """The real clock and the real transports."""

    def now_ns(self) -> int:
        return time.time_ns()

    def monotonic(self) -> float:
        return time.monotonic()

    def wait(self, stop: threading.Event, seconds: float) -> bool:
        return stop.wait(seconds)

    def open(self, kind: str, opener: Callable[..., Any], url: str, **kw: Any) -> Any:
        return opener(url, **kw)
