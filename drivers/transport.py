"""Transports opened from URLs (DESIGN.md §10); drivers never open OS devices themselves."""

from __future__ import annotations

import serial


def open_serial(url: str, timeout: float = 0.1, **settings) -> serial.SerialBase:
    """A serial port by pyserial's `serial_for_url`: a device path, `socket://`, `rfc2217://`,
    `loop://`, ... with the line settings of the device."""
    return serial.serial_for_url(url, timeout=timeout, **settings)


def open_can(url: str, **kwargs):
    """A python-can bus from a URL: `socketcand://host:port/channel`, `socketcan://can0`,
    `virtual://channel`, or `<interface>://<channel>` for any python-can interface."""
    import can
    from urllib.parse import urlparse
    u = urlparse(url)
    if not u.scheme:
        raise ValueError(f"CAN transport {url!r}: expected <interface>://…")
    if u.scheme == "socketcand":
        if not u.hostname or not u.port:
            raise ValueError(f"CAN transport {url!r}: expected socketcand://host:port/channel")
        return can.Bus(interface="socketcand", host=u.hostname, port=u.port, channel=u.path.strip("/") or "can0",
                       **kwargs)
    return can.Bus(interface=u.scheme, channel=(u.netloc + u.path).strip("/"), **kwargs)
