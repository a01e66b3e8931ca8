"""Running under systemd: logs to journald with structured fields, and the service notifications.

Both speak systemd's documented datagram protocols on Unix sockets (no dependency):
- journald's native protocol (systemd.journal-fields(7), "Native Journal Protocol"): one datagram
  of `FIELD=value\\n` lines per entry; a value holding a newline is sent as `FIELD\\n`, its length
  as 64-bit little-endian, the bytes, `\\n`.
- sd_notify(3): `READY=1`, `STATUS=...`, `STOPPING=1`, `WATCHDOG=1` to `$NOTIFY_SOCKET`.

Fields lvmd adds to every entry: `LVMD_SITE`, `LVMD_ROLE`, and from a record's extras
`LVMD_DEVICE`, `LVMD_SENSOR`, `LVMD_TARGET`, `LVMD_EVENT` (e.g. `journalctl LVMD_DEVICE=cricket-A`).
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import traceback

JOURNAL_SOCKET = "/run/systemd/journal/socket"
#: Where the entries go instead ($LVMD_JOURNAL_SOCKET): a test's socket, a container's bind mount.
JOURNAL_SOCKET_ENV = "LVMD_JOURNAL_SOCKET"
#: A datagram larger than this is not accepted by journald without passing a memfd; longer
#: messages are cut (and say so) rather than lost.
MAX_ENTRY_BYTES = 48 * 1024
EXTRA_FIELDS = ("device", "sensor", "target", "event")
#: logging level → syslog priority (journald's PRIORITY field)
PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


def _field(name: str, value: object) -> bytes:
    data = str(value).encode("utf-8", "replace")
    if b"\n" in data:
        return name.encode() + b"\n" + struct.pack("<Q", len(data)) + data + b"\n"
    return name.encode() + b"=" + data + b"\n"


class JournalHandler(logging.Handler):
    """A logging handler writing each record to journald with structured fields (module docstring)."""

    def __init__(self, identifier: str = "lvmd", socket_path: str | None = None, **fields: str) -> None:
        super().__init__()
        self.identifier = identifier
        self.socket_path = socket_path or os.environ.get(JOURNAL_SOCKET_ENV) or JOURNAL_SOCKET
        self.fields = {f"LVMD_{k.upper()}": v for k, v in fields.items() if v}
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

    def set_fields(self, **fields: str) -> None:
        self.fields.update({f"LVMD_{k.upper()}": v for k, v in fields.items() if v})

    def entry(self, record: logging.LogRecord) -> bytes:
        message = record.getMessage()
        if record.exc_info:
            message += "\n" + "".join(traceback.format_exception(*record.exc_info))
        if len(message) > MAX_ENTRY_BYTES:
            message = message[:MAX_ENTRY_BYTES] + " [cut]"
        parts = [
            _field("MESSAGE", message),
            _field("PRIORITY", PRIORITY.get(record.levelno, 6)),
            _field("SYSLOG_IDENTIFIER", self.identifier),
            _field("LOGGER", record.name),
            _field("CODE_FILE", record.pathname),
            _field("CODE_LINE", record.lineno),
            _field("CODE_FUNC", record.funcName),
            _field("THREAD_NAME", record.threadName),
        ]
        parts += [_field(k, v) for k, v in self.fields.items()]
        for name in EXTRA_FIELDS:
            v = getattr(record, name, None)
            if v is not None:
                parts.append(_field(f"LVMD_{name.upper()}", v))
        return b"".join(parts)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self._sock.sendto(self.entry(record), self.socket_path)
        except Exception:  # logging must never stop the daemon
            self.handleError(record)

    def close(self) -> None:
        self._sock.close()
        super().close()


def journal_wanted(choice: str) -> bool:
    """`--log journal|stderr|auto`: auto means journald when systemd connected our stderr to it
    (it sets $JOURNAL_STREAM to stderr's device:inode) and its socket is there."""
    if choice != "auto":
        return choice == "journal"
    stream = os.environ.get("JOURNAL_STREAM", "")
    if not stream or not os.path.exists(os.environ.get(JOURNAL_SOCKET_ENV) or JOURNAL_SOCKET):
        return False
    try:
        st = os.fstat(2)
    except OSError:
        return False
    return stream == f"{st.st_dev}:{st.st_ino}"


def notify(*states: str) -> bool:
    """sd_notify(3): send the states (e.g. "READY=1") to $NOTIFY_SOCKET; False when not under systemd."""
    path = os.environ.get("NOTIFY_SOCKET")
    if not path:
        return False
    if path.startswith("@"):  # abstract namespace
        path = "\0" + path[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto("\n".join(states).encode(), path)
        return True
    except OSError:
        return False


def watchdog_interval_s() -> float | None:
    """Half of systemd's WatchdogSec= (as $WATCHDOG_USEC for this process), or None."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid != str(os.getpid())):
        return None
    try:
        return int(usec) / 2e6
    except ValueError:
        return None
