"""A device's TCP byte stream (`socket://host:port`) with the part of pyserial's port interface the
drivers use: `read`, `write`, `in_waiting`, `timeout`, `close`, and `read_available`.

Why not pyserial's own `socket://` handler: it keeps the socket non-blocking and calls select()
before every recv(), and its `in_waiting` is a select() too, so `transport.read_available` made
about seven system calls per read, each of which gives up the interpreter lock and takes it back.
On an acquisition node with twenty device threads every such hand-over is a wait for the lock, two
context switches and a few futex calls. Here the socket blocks in recv() for at most the port's
time-out (the kernel's SO_RCVTIMEO), so a read of what has arrived is one system call
(docs/performance.md, "a tenth session"). Serial ports, `rfc2217://` and the other URLs stay with
pyserial.
"""

from __future__ import annotations

import fcntl
import socket
import struct
import termios
import time

_INT = struct.Struct("i")


def _receive_timeout(sock: socket.socket, seconds: float | None, current: float | None) -> float | None:
    """Make a blocking socket's recv() wait at most `seconds` (None: no limit) by SO_RCVTIMEO and
    return the value now set. `current` is the value set before: within 10 % of it nothing is
    done, since a driver asks for the same time-out read after read (-1: nothing set yet)."""
    if seconds is None:
        if current is None:
            return None
        usec = 0  # SO_RCVTIMEO 0: no limit
    else:
        seconds = max(seconds, 1e-3)  # 0 would mean no limit
        if current is not None and 0.9 * seconds <= current <= 1.1 * seconds:
            return current
        usec = int(seconds * 1e6)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", *divmod(usec, 1_000_000)))
    return seconds


class TcpPort:
    """`socket://host:port`: a TCP connection read and written as a serial port (pyserial
    semantics: `read(n)` waits up to `timeout` for n bytes and returns what it has; `timeout` None
    waits for ever, 0 never waits). Line settings (baud rate, parity, ...) belong to whatever serves
    the device on the other side and are accepted and ignored, as pyserial's handler does."""

    def __init__(self, host: str, port: int, timeout: float | None = None, connect_timeout_s: float = 2.0) -> None:
        self.url = f"socket://{host}:{port}"
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as e:
            raise OSError(f"could not open port {self.url}: {e}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock.settimeout(None)  # blocking: SO_RCVTIMEO bounds every recv
        self._rcvtimeo: float | None = -1.0
        self._timeout: float | None = None
        self.timeout = timeout
        self.is_open = True

    # --- pyserial's interface -------------------------------------------------------------------
    @property
    def timeout(self) -> float | None:
        return self._timeout

    @timeout.setter
    def timeout(self, value: float | None) -> None:
        if value is not None and value < 0:
            raise ValueError(f"timeout must be None or ≥ 0, got {value}")
        self._timeout = value

    @property
    def in_waiting(self) -> int:
        """Bytes received and not read yet (FIONREAD)."""
        return _INT.unpack(fcntl.ioctl(self._sock.fileno(), termios.FIONREAD, _INT.pack(0)))[0]

    def read(self, size: int = 1) -> bytes:
        out = b""
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        while len(out) < size:
            left = None if deadline is None else deadline - time.monotonic()
            chunk = self._recv(size - len(out), left if left is None or left > 0 else 0.0)
            if not chunk:
                break
            out += chunk
        return out

    def read_available(self, max_bytes: int = 65536) -> bytes:
        """What has arrived, waiting up to `timeout` for the first byte: one recv()."""
        return self._recv(max_bytes, self._timeout)

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise OSError(f"{self.url}: port is closed")
        self._sock.sendall(data)
        return len(data)

    def close(self) -> None:
        self.is_open = False
        self._sock.close()

    # --- the socket -------------------------------------------------------------------------------
    def _recv(self, n: int, wait_s: float | None) -> bytes:
        """Up to n bytes, waiting at most `wait_s` (None: for ever) for the first; b"" on time-out.
        A connection the device closed is an OSError (the driver's "device lost")."""
        if not self.is_open:
            raise OSError(f"{self.url}: port is closed")
        try:
            if wait_s is not None and wait_s <= 0:
                data = self._sock.recv(n, socket.MSG_DONTWAIT)
            else:
                self._rcvtimeo = _receive_timeout(self._sock, wait_s, self._rcvtimeo)
                data = self._sock.recv(n)
        except (BlockingIOError, TimeoutError):  # EAGAIN: nothing there, or SO_RCVTIMEO ran out
            return b""
        if not data:
            raise OSError(f"{self.url}: the device closed the connection")
        return data
