"""Transports opened from URLs (DESIGN.md §10); drivers never open OS devices themselves."""

from __future__ import annotations

import serial


def open_serial(url: str, timeout: float = 0.1, **settings) -> serial.SerialBase:
    """A serial port by pyserial's `serial_for_url`: a device path, `socket://`, `rfc2217://`,
    `loop://`, ... with the line settings of the device."""
    return serial.serial_for_url(url, timeout=timeout, **settings)
