"""Replaying a device from its recording (drivers.recording): no device at all. Transports are
fakes that hand out the recorded input at its recorded host times, and the clock is virtual: it
moves to each delivered item's time, or by the driver's own time-outs and waits. A replay is
therefore deterministic and runs as fast as the driver can parse (`pace="fast"`) or at the
recorded pace (`pace="recorded"`) (docs/recording.md)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import can

from drivers.io import LiveIO
from drivers.recording import chunk_bytes


class ReplayEnded(OSError):
    """The recording has no more input: the replay of this device is over."""


class ReplayIO(LiveIO):
    """Replays one device's recording; see the module docstring. When the recording is exhausted,
    or `cancel` is set (the replay was stopped: a signal), it sets `stop` (the driver's run loop
    then returns) and raises `ReplayEnded`."""

    #: A recorded close that the driver does not reproduce by itself is forced after this long.
    CLOSE_SLACK_NS = 10_000_000_000

    def __init__(
        self,
        events: list[dict[str, Any]],
        stop: threading.Event,
        pace: str = "fast",
        t0_ns: int | None = None,
        cancel: threading.Event | None = None,
    ) -> None:
        if pace not in ("fast", "recorded"):
            raise ValueError(f"pace {pace!r}: expected 'fast' or 'recorded'")
        self.events = events
        self.i = 0
        self.stop = stop
        self.cancel = cancel or threading.Event()
        self.pace = pace
        self.t = events[0]["t"] if events else 0
        self._wall0 = time.monotonic()
        self._t0 = t0_ns if t0_ns is not None else self.t  # recorded time at the wall-clock start
        self.tx_mismatches = 0
        self.pending = b""

    # --- the virtual clock --------------------------------------------------------------------
    def _advance(self, t: int) -> None:
        if t > self.t:
            self.t = t
            if self.pace == "recorded":
                lag = (self.t - self._t0) / 1e9 - (time.monotonic() - self._wall0)
                if lag > 0 and self.cancel.wait(lag):
                    self.stop.set()

    def now_ns(self) -> int:
        return self.t

    def monotonic(self) -> float:
        return self.t / 1e9

    def wait(self, stop: threading.Event, seconds: float) -> bool:
        if stop.is_set():
            return True
        self._advance(self.t + int(max(seconds, 0.0) * 1e9))
        return stop.is_set()

    # --- the event cursor ---------------------------------------------------------------------
    def _end(self) -> ReplayEnded:
        self.stop.set()
        return ReplayEnded("end of recording")

    def _skip_tx(self) -> None:
        while self.i < len(self.events) and self.events[self.i]["ev"] == "tx":
            self.i += 1

    def next_input(self, timeout_s: float | None) -> dict[str, Any] | None:
        """The next recorded input if it arrives within `timeout_s` of now (else None after the
        time-out); raises OSError where the recording has an error or its session closed."""
        self._skip_tx()
        if self.i >= len(self.events) or self.cancel.is_set():
            raise self._end()
        ev = self.events[self.i]
        deadline = self.t + int((timeout_s if timeout_s is not None else 1.0) * 1e9)
        if ev["ev"] in ("rx", "error") and ev["t"] <= deadline:
            self.i += 1
            self._advance(ev["t"])
            if ev["ev"] == "error":
                raise OSError(ev.get("error", "recorded I/O error"))
            return ev
        if ev["ev"] in ("close", "open", "open_failed"):
            rest = self.events[self.i :]
            if all(e["ev"] in ("close", "tx") for e in rest):
                raise self._end()
            if self.t > ev["t"] + self.CLOSE_SLACK_NS:
                raise OSError("recorded session ended")
        self._advance(deadline if ev["t"] > deadline else self.t)
        return None

    def ready_bytes(self) -> int:
        """Bytes of the recorded input already due (serial `in_waiting`)."""
        n, j = len(self.pending), self.i
        while j < len(self.events) and self.events[j]["ev"] in ("rx", "tx"):
            e = self.events[j]
            if e["ev"] == "rx":
                if e["t"] > self.t:
                    break
                n += len(e["text"]) if "text" in e else len(e["data"]) // 2
            j += 1
        return n

    def open(self, kind: str, opener: Callable[..., Any], url: str, **kw: Any) -> Any:
        while self.i < len(self.events) and self.events[self.i]["ev"] not in ("open", "open_failed"):
            self.i += 1  # input the live driver never read (it closed first)
        if self.i >= len(self.events):
            raise self._end()
        ev = self.events[self.i]
        self.i += 1
        self._advance(ev["t"])
        if ev["ev"] == "open_failed":
            raise OSError(ev.get("error", "recorded open failure"))
        return _FAKES[kind](self, kw)

    def closed(self) -> None:
        self._skip_tx()
        if self.i < len(self.events) and self.events[self.i]["ev"] == "close":
            self._advance(self.events[self.i]["t"])
            self.i += 1


class _FakeSerial:
    def __init__(self, io: ReplayIO, kw: dict[str, Any]) -> None:
        self.io, self.timeout = io, kw.get("timeout", 0.1)

    @property
    def in_waiting(self) -> int:
        return self.io.ready_bytes()

    def read(self, n: int = 1) -> bytes:
        io = self.io
        if not io.pending:
            ev = io.next_input(self.timeout)
            if ev is None:
                return b""
            io.pending = chunk_bytes(ev)
        out, io.pending = io.pending[:n], io.pending[n:]
        while len(out) < n and io.ready_bytes() > len(io.pending):
            ev = io.next_input(0.0)  # more input already due: pyserial returns it together
            if ev is None:
                break
            chunk = chunk_bytes(ev)
            take = n - len(out)
            out, io.pending = out + chunk[:take], chunk[take:]
        return out

    def write(self, data: bytes) -> int:
        return len(data)

    def close(self) -> None:
        self.io.pending = b""
        self.io.closed()


class _FakeCan:
    def __init__(self, io: ReplayIO, kw: dict[str, Any]) -> None:
        self.io = io

    def recv(self, timeout: float | None = None) -> can.Message | None:
        ev = self.io.next_input(timeout)
        if ev is None:
            return None
        c = ev["can"]
        return can.Message(
            arbitration_id=c["id"], is_extended_id=c["ext"], data=bytes.fromhex(c["data"]), timestamp=c["ts"]
        )

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        return None

    def shutdown(self) -> None:
        self.io.closed()


class _FakeHid:
    def __init__(self, io: ReplayIO, kw: dict[str, Any]) -> None:
        self.io = io

    def read(self, timeout_s: float) -> bytes | None:
        ev = self.io.next_input(timeout_s)
        return None if ev is None else chunk_bytes(ev)

    def write(self, report: bytes) -> None:
        return None

    def close(self) -> None:
        self.io.closed()


_FAKES = {"serial": _FakeSerial, "can": _FakeCan, "hid": _FakeHid}
