"""Recording a device: every byte (or CAN frame, or HID report) in both directions, every open,
close and I/O error, with its host time, in a `lvm.rec/2` file (docs/recording.md); and reading
such a file back, checked line by line (`read_recording`), for the replay (drivers.replay).

A chunk of bytes is `text` (a JSON string) when every byte is printable ASCII, tab, CR or LF, so a
text protocol's recording reads in a diff, else `data` (hex). `lvm.rec/1` files (hex only) are read too.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import IO, Any

import can

from drivers.io import LiveIO
from drivers.transport import read_available
from lvmd.errors import LvmdError, WireError
from lvmd.model import parse_json

REC_FORMAT = "lvm.rec/2"
#: Formats `read_recording` accepts: /1 had hex chunks only.
READABLE_FORMATS = ("lvm.rec/1", REC_FORMAT)
_TEXT_BYTES = frozenset(range(0x20, 0x7F)) | {0x09, 0x0A, 0x0D}


def chunk_fields(data: bytes) -> dict[str, str]:
    """A chunk of device bytes as a recording stores it: {"text": ...} or {"data": hex}."""
    if data and _TEXT_BYTES.issuperset(data):
        return {"text": data.decode("ascii")}
    return {"data": data.hex()}


def chunk_bytes(ev: dict[str, Any]) -> bytes:
    """The device bytes of a recorded rx/tx chunk (`text` or `data`)."""
    text = ev.get("text")
    return text.encode("ascii") if text is not None else bytes.fromhex(ev["data"])


class RecordWriter:
    """Appends events to one device's `lvm.rec/2` file: a JSON header line, then one JSON object per
    event: {"t": host ns, "ev": "open"|"open_failed"|"rx"|"tx"|"error"|"close", ...}."""

    def __init__(self, stream: IO[str], header: dict[str, Any]) -> None:
        self._f = stream
        self._lock = threading.Lock()
        self.events = 0
        #: the time of the newest input not yet taken by the driver's clock (RecordingIO.now_ns)
        self.input_ns: int | None = None
        self._write({"format": REC_FORMAT, **header})

    def _write(self, obj: dict[str, Any]) -> None:
        with self._lock:
            if self._f.closed:  # a driver thread still reading after the stop
                return
            self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")
            self._f.flush()
            self.events += 1

    def event(self, ev: str, **fields: Any) -> None:
        t = time.time_ns()
        if ev == "rx":
            self.input_ns = t
        self._write({"t": t, "ev": ev, **fields})

    def append(self, event: dict[str, Any]) -> None:
        """An event as it is, its time kept (a recording written again in the current format)."""
        self._write(event)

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
            self._rec.event("rx", **chunk_fields(bytes(data)))
        return data

    def read_available(self, max_bytes: int = 65536) -> bytes:
        """`transport.read_available` of the port, recorded as one input."""
        data = self._io(read_available, self._h, max_bytes)
        if data:
            self._rec.event("rx", **chunk_fields(bytes(data)))
        return data

    def write(self, data: bytes) -> int | None:
        self._rec.event("tx", **chunk_fields(bytes(data)))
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
            self._rec.event("rx", **chunk_fields(bytes(rep)))
        return rep

    def write(self, report: bytes) -> None:
        self._rec.event("tx", **chunk_fields(bytes(report)))
        return self._io(self._h.write, report)

    def close(self) -> None:
        self._closed()
        self._h.close()


TAPS = {"serial": SerialTap, "can": CanTap, "hid": HidTap}


class RecordingIO(LiveIO):
    """Live transports with every exchange written to `rec`."""

    def __init__(self, rec: RecordWriter) -> None:
        self.rec = rec

    def now_ns(self) -> int:
        """The recorded time of the input just read, the first time the driver asks after it (it
        stamps what it read with it), else the clock: the stamps are then those a replay gives,
        exactly. Before, the driver's clock ran after the recorder had written and flushed the
        input, and under load that was milliseconds later than the recorded time (the cause of
        test_record_replay_live's failure under load, issue 34 item 4)."""
        t, self.rec.input_ns = self.rec.input_ns, None
        return t if t is not None else time.time_ns()

    def open(self, kind: str, opener: Callable[..., Any], url: str, **kw: Any) -> Any:
        try:
            handle = opener(url, **kw)
        except Exception as e:
            self.rec.event("open_failed", kind=kind, error=str(e), error_type=type(e).__name__)
            raise
        self.rec.event("open", kind=kind, url=url)
        return TAPS[kind](handle, self.rec)


class RecordingError(LvmdError, ValueError):
    """A recording file that cannot be replayed (says the file and line)."""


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
    """An rx/tx event carries `text` (printable ASCII, tab, CR, LF), `data` (hex) or `can`
    {id: int, ext: bool, data: hex, ts: number}."""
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
    if "text" in ev:
        return isinstance(ev["text"], str) and bool(ev["text"]) and _TEXT_BYTES.issuperset(ev["text"].encode("utf-8"))
    return _hex(ev.get("data"))


#: What a cut recording's error suggests.
SALVAGE_HINT = "the recording was cut short (its writer killed?); --salvage replays the events before the cut"


def read_recording(
    path: str, stream: IO[str] | None = None, salvage: bool = False
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The header and the events of a `lvm.rec/1` or `/2` file (or of `stream`, named `path` in errors),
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
                if obj.get("format") not in READABLE_FORMATS:
                    raise RecordingError(
                        f"{path}:1: expected a {' or '.join(READABLE_FORMATS)} header, got {obj.get('format')!r}"
                    )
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
                raise RecordingError(
                    f'{path}:{lineno}: {obj["ev"]} event without printable "text", hex "data" or a CAN frame'
                )
            if "text" in obj and header.get("format") == "lvm.rec/1":
                raise RecordingError(f'{path}:{lineno}: "text" chunks are lvm.rec/2, the header says lvm.rec/1')
            events.append(obj)
    if header is None:
        raise RecordingError(f"{path}: empty file")
    return header, events
