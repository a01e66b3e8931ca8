"""Transports opened from URLs (DESIGN.md §10); drivers never open OS devices themselves."""

from __future__ import annotations

import errno
import os
import select
from urllib.parse import urlparse

import serial

from drivers.tcp_port import TcpPort


def open_serial(url: str, timeout: float = 0.1, **settings):
    """A serial port by pyserial's `serial_for_url` (a device path, `rfc2217://`, `loop://`, ...)
    with the line settings of the device; `socket://host:port` is a `drivers.tcp_port.TcpPort`
    (the same interface, one system call per read)."""
    if url.startswith("socket://"):
        u = urlparse(url)
        if not u.hostname or not u.port:
            raise ValueError(f"serial transport {url!r}: expected socket://host:port")
        return TcpPort(u.hostname, u.port, timeout)
    return serial.serial_for_url(url, timeout=timeout, **settings)


def open_can(url: str, **kwargs):
    """A python-can bus from a URL: `socketcand://host:port/channel`, `socketcan://can0`,
    `virtual://channel`, or `<interface>://<channel>` for any python-can interface."""
    import can

    u = urlparse(url)
    if not u.scheme:
        raise ValueError(f"CAN transport {url!r}: expected <interface>://…")
    if u.scheme == "socketcand":
        if not u.hostname or not u.port:
            raise ValueError(f"CAN transport {url!r}: expected socketcand://host:port/channel")
        return can.Bus(
            interface="socketcand", host=u.hostname, port=u.port, channel=u.path.strip("/") or "can0", **kwargs
        )
    return can.Bus(interface=u.scheme, channel=(u.netloc + u.path).strip("/"), **kwargs)


def read_available(port, max_bytes: int = 65536) -> bytes:
    """Wait up to the port's time-out for input, then take all that is already there, in as few
    system calls as the port allows (each hands the interpreter lock over):

    - a port with its own `read_available` (`TcpPort`: one recv(); the recorder's tap, which records
      what the port under it gave) uses it;
    - a POSIX serial port: one select() and one read() (`_read_posix`);
    - any other (`rfc2217://`, `loop://`, a replay's port): `port.read(port.in_waiting or 1)`, the
      usual idiom, except that pyserial's own `socket://` ports report `in_waiting` as 1 whenever
      anything is readable (8,556 reads for 55 emScon packets, measured), so after the first byte
      a zero time-out read takes what the OS holds without waiting to fill `max_bytes`."""
    if hasattr(type(port), "read_available"):
        return port.read_available(max_bytes)
    if type(port).__module__ == "serial.serialposix":
        return _read_posix(port, max_bytes)
    n = port.in_waiting
    if n > 1:
        return port.read(n)
    first = port.read(1)
    if not first:
        return b""
    n = port.in_waiting
    if not n:
        return first
    if not type(getattr(port, "wrapped", port)).__module__.endswith("protocol_socket"):
        return first + port.read(n)
    timeout = port.timeout
    port.timeout = 0
    try:
        return first + port.read(max_bytes)
    finally:
        port.timeout = timeout


def _read_posix(port, max_bytes: int) -> bytes:
    """A POSIX serial port's input: the select() and read() pyserial's `read` makes, once.

    `port.read(port.in_waiting)` after a `read(1)` made an ioctl, two select()s and two read()s, and
    each system call gives up the interpreter lock and takes it back, which on a node of twenty
    device threads is a wait for the lock each (docs/performance.md, "a tenth session"). The errors
    are pyserial's: a port that is readable but gives nothing is a disconnected device."""
    fd = port.fd
    if fd is None:
        raise serial.PortNotOpenError()
    try:
        ready, _, _ = select.select([fd], [], [], port.timeout)
        if not ready:
            return b""
        data = os.read(fd, max_bytes)
    except OSError as e:
        if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
            return b""
        raise serial.SerialException(f"read failed: {e}") from None
    if not data:
        raise serial.SerialException("device reports readiness to read but returned no data (device disconnected?)")
    return data
