"""A driver's view of time and transports: live, recorded, or replayed from a recording.

Every driver opens its transport and reads the clock through `Driver.io`, so one driver code path
serves three uses:

- `LiveIO`: the OS transports and the wall clock (the daemon).
- `RecordingIO`: the same, and every byte (or CAN frame, or HID report) in both directions, every
  open, close and I/O error, written with its host time to a `lvm.rec/1` file (docs/recording.md).
- `ReplayIO`: no device at all. Transports are fakes that hand out the recorded input at its
  recorded host times, and the clock is virtual: it moves to each delivered item's time, or by the
  driver's own time-outs and waits. A replay is therefore deterministic and runs as fast as the
  driver can parse (`pace="fast"`) or at the recorded pace (`pace="recorded"`).

Transport kinds: "serial" (pyserial-like: read, write, in_waiting, close), "can" (python-can-like:
recv, send, shutdown) and "hid" (read(timeout) -> report or None, write, close).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import IO, Any

import can

from lvmd.errors import LvmdError, WireError
from lvmd.model import parse_json

REC_FORMAT = "lvm.rec/1"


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


# --- recording ------------------------------------------------------------------------------------


class RecordWriter:
    """Appends events to one device's `lvm.rec/1` file: a JSON header line, then one JSON object per
    event: {"t": host ns, "ev": "open"|"open_failed"|"rx"|"tx"|"error"|"close", ...}."""

    def __init__(self, stream: IO[str], header: dict[str, Any]) -> None:
        self._f = stream
        self._lock = threading.Lock()
        self.events = 0
        self._write({"format": REC_FORMAT, **header})

    def _write(self, obj: dict[str, Any]) -> None:
        with self._lock:
            if self._f.closed:  # a driver thread still reading after the stop
                return
            self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")
            self._f.flush()
            self.events += 1

    def event(self, ev: str, **fields: Any) -> None:
        self._write({"t": time.time_ns(), "ev": ev, **fields})

    def close(self) -> None:
        with self._lock:
            self._f.close()


def _can_fields(msg: can.Message) -> dict[str, Any]:
    return {
        "id": msg.arbitration_id,
        "ext": bool(msg.is_extended_id),
        "data": bytes(msg.data).hex(),
        "ts": msg.timestamp,
    }


class _Tap:
    """Wraps a live handle; every input, output, error and the close go to the writer."""

    def __init__(self, handle: Any, rec: RecordWriter) -> None:
        self._h, self._rec = handle, rec

    def __getattr__(self, name: str) -> Any:
        return getattr(self._h, name)

    def _io(self, fn: Callable[..., Any], *a: Any) -> Any:
        try:
            return fn(*a)
        except OSError as e:
            self._rec.event("error", error=str(e))
            raise

    def _closed(self) -> None:
        self._rec.event("close")


class SerialTap(_Tap):
    @property
    def wrapped(self) -> Any:
        return self._h

    @property
    def timeout(self) -> float | None:
        return self._h.timeout

    @timeout.setter
    def timeout(self, value: float | None) -> None:
        self._h.timeout = value

    @property
    def in_waiting(self) -> int:
        return self._io(lambda: self._h.in_waiting)

    def read(self, n: int = 1) -> bytes:
        data = self._io(self._h.read, n)
        if data:
            self._rec.event("rx", data=bytes(data).hex())
        return data

    def write(self, data: bytes) -> int | None:
        self._rec.event("tx", data=bytes(data).hex())
        return self._io(self._h.write, data)

    def close(self) -> None:
        self._closed()
        self._h.close()


class CanTap(_Tap):
    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._io(self._h.recv, timeout)
        if msg is not None:
            self._rec.event("rx", can=_can_fields(msg))
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._rec.event("tx", can=_can_fields(msg))
        return self._io(self._h.send, msg, timeout)

    def shutdown(self) -> None:
        self._closed()
        self._h.shutdown()


class HidTap(_Tap):
    def read(self, timeout_s: float) -> bytes | None:
        rep = self._io(self._h.read, timeout_s)
        if rep:
            self._rec.event("rx", data=bytes(rep).hex())
        return rep

    def write(self, report: bytes) -> None:
        self._rec.event("tx", data=bytes(report).hex())
        return self._io(self._h.write, report)

    def close(self) -> None:
        self._closed()
        self._h.close()


TAPS = {"serial": SerialTap, "can": CanTap, "hid": HidTap}


class RecordingIO(LiveIO):
    """Live transports with every exchange written to `rec`."""

    def __init__(self, rec: RecordWriter) -> None:
        self.rec = rec

    def open(self, kind: str, opener: Callable[..., Any], url: str, **kw: Any) -> Any:
        try:
            handle = opener(url, **kw)
        except Exception as e:
            self.rec.event("open_failed", kind=kind, error=str(e), error_type=type(e).__name__)
            raise
        self.rec.event("open", kind=kind, url=url)
        return TAPS[kind](handle, self.rec)


# --- replay ---------------------------------------------------------------------------------------


class RecordingError(LvmdError, ValueError):
    """A recording file that cannot be replayed (says the file and line)."""


class ReplayEnded(OSError):
    """The recording has no more input: the replay of this device is over."""


#: Longest line of a recording (a read of up to 64 KiB of device bytes, hex-encoded, and its fields).
MAX_RECORD_LINE = 256 * 1024


def _hex(v: Any) -> bool:
    if not isinstance(v, str):
        return False
    try:
        bytes.fromhex(v)
    except ValueError:
        return False
    return True


def _valid_bytes(ev: dict[str, Any]) -> bool:
    """An rx/tx event carries `data` (hex) or `can` {id: int, ext: bool, data: hex, ts: number}."""
    if "can" in ev:
        c = ev["can"]
        return (
            isinstance(c, dict)
            and isinstance(c.get("id"), int)
            and not isinstance(c.get("id"), bool)
            and 0 <= c["id"] < 2**29
            and isinstance(c.get("ext"), bool)
            and _hex(c.get("data"))
            and len(c["data"]) <= 128
            and isinstance(c.get("ts"), (int, float))
        )
    return _hex(ev.get("data"))


#: What a cut recording's error suggests.
SALVAGE_HINT = "the recording was cut short (its writer killed?); --salvage replays the events before the cut"


def read_recording(
    path: str, stream: IO[str] | None = None, salvage: bool = False
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The header and the events of a `lvm.rec/1` file (or of `stream`, named `path` in errors),
    checked line by line. A last line cut in the middle is an error, or with `salvage` dropped."""
    events: list[dict[str, Any]] = []
    with stream if stream is not None else open(path, encoding="utf-8") as f:
        header = None
        for lineno, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                obj = parse_json(line, MAX_RECORD_LINE)
            except WireError as e:
                if not line.endswith("\n"):  # the last line, without its newline: a cut
                    if salvage and header is not None:
                        break
                    raise RecordingError(f"{path}:{lineno}: ends in the middle of a line: {SALVAGE_HINT}") from None
                raise RecordingError(f"{path}:{lineno}: {e.message}") from None
            if not isinstance(obj, dict):
                raise RecordingError(f"{path}:{lineno}: expected a JSON object")
            if header is None:
                if obj.get("format") != REC_FORMAT:
                    raise RecordingError(f"{path}:1: expected a {REC_FORMAT} header, got {obj.get('format')!r}")
                header = obj
                continue
            if not isinstance(obj.get("t"), int) or obj.get("ev") not in (
                "open",
                "open_failed",
                "rx",
                "tx",
                "error",
                "close",
            ):
                raise RecordingError(f'{path}:{lineno}: expected {{"t": int, "ev": ...}}, got {line[:80]!r}')
            if obj["ev"] in ("rx", "tx") and not _valid_bytes(obj):
                raise RecordingError(f'{path}:{lineno}: {obj["ev"]} event without hex "data" or a CAN frame')
            events.append(obj)
    if header is None:
        raise RecordingError(f"{path}: empty file")
    return header, events


class ReplayIO(LiveIO):
    """Replays one device's recording; see the module docstring. When the recording is exhausted it
    sets `stop` (the driver's run loop then returns) and raises `ReplayEnded`."""

    #: A recorded close that the driver does not reproduce by itself is forced after this long.
    CLOSE_SLACK_NS = 10_000_000_000

    def __init__(
        self, events: list[dict[str, Any]], stop: threading.Event, pace: str = "fast", t0_ns: int | None = None
    ) -> None:
        if pace not in ("fast", "recorded"):
            raise ValueError(f"pace {pace!r}: expected 'fast' or 'recorded'")
        self.events = events
        self.i = 0
        self.stop = stop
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
                if lag > 0:
                    time.sleep(lag)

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
        if self.i >= len(self.events):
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
                n += len(e["data"]) // 2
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
            io.pending = bytes.fromhex(ev["data"])
        out, io.pending = io.pending[:n], io.pending[n:]
        while len(out) < n and io.ready_bytes() > len(io.pending):
            ev = io.next_input(0.0)  # more input already due: pyserial returns it together
            if ev is None:
                break
            chunk = bytes.fromhex(ev["data"])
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
        return None if ev is None else bytes.fromhex(ev["data"])

    def write(self, report: bytes) -> None:
        return None

    def close(self) -> None:
        self.io.closed()


_FAKES = {"serial": _FakeSerial, "can": _FakeCan, "hid": _FakeHid}
