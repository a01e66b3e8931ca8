"""drivers.transport.read_available on a POSIX serial port (a pty): all that arrived in one call,
b"" after the port's time-out, and a device gone is pyserial's SerialException (an OSError)."""

from __future__ import annotations

import os
import time

import pytest
import serial

from drivers.transport import open_serial, read_available


@pytest.fixture
def pty_port():
    master, slave = os.openpty()
    port = open_serial(os.ttyname(slave), timeout=0.2)
    os.close(slave)
    assert type(port).__module__ == "serial.serialposix"
    yield port, master
    port.close()
    try:
        os.close(master)
    except OSError:
        pass


def test_it_takes_all_that_arrived_and_waits_at_most_the_timeout(pty_port):
    port, master = pty_port
    t0 = time.monotonic()
    assert read_available(port) == b""
    assert 0.15 < time.monotonic() - t0 < 1.0
    os.write(master, b"%R1P,0,0:0,1\r\n" * 20)
    time.sleep(0.05)
    got = b""
    while len(got) < 14 * 20:
        chunk = read_available(port)
        assert chunk, "input that arrived was not returned"
        got += chunk
    assert got == b"%R1P,0,0:0,1\r\n" * 20


def test_a_device_gone_is_an_oserror(pty_port):
    port, master = pty_port
    os.close(master)
    with pytest.raises(OSError):
        for _ in range(3):
            read_available(port)
    port.close()
    with pytest.raises(OSError):
        read_available(port)
