"""drivers.tcp_port.TcpPort: `socket://` ports with pyserial's read semantics, one recv() per
`read_available`, the device's close as a lost device, and the recorder's tap around it."""

from __future__ import annotations

import io
import json
import socket
import time

import pytest

from drivers.recording import RecordWriter, SerialTap, chunk_bytes
from drivers.tcp_port import TcpPort
from drivers.transport import open_serial, read_available


@pytest.fixture
def pair():
    """A TcpPort connected to a server socket the test writes with."""
    server = socket.create_server(("127.0.0.1", 0))
    port = open_serial(f"socket://127.0.0.1:{server.getsockname()[1]}", timeout=0.2)
    peer, _ = server.accept()
    yield port, peer
    port.close()
    peer.close()
    server.close()


def test_socket_urls_open_a_tcp_port_and_others_stay_with_pyserial():
    with pytest.raises(ValueError, match="socket://host:port"):
        open_serial("socket://nohost")
    assert type(open_serial("loop://", timeout=0.1)).__module__.startswith("serial")


def test_a_refused_connection_names_the_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    free = s.getsockname()[1]
    s.close()
    with pytest.raises(OSError, match=f"socket://127.0.0.1:{free}"):
        TcpPort("127.0.0.1", free, 0.1)


def test_read_waits_for_its_count_or_the_timeout(pair):
    port, peer = pair
    peer.sendall(b"abc")
    t0 = time.monotonic()
    assert port.read(3) == b"abc"
    assert time.monotonic() - t0 < 0.1  # had them all: no wait
    peer.sendall(b"de")
    t0 = time.monotonic()
    assert port.read(5) == b"de"  # pyserial: what it has once the timeout is over
    assert 0.15 < time.monotonic() - t0 < 1.0
    port.timeout = 0
    t0 = time.monotonic()
    assert port.read(1) == b""
    assert time.monotonic() - t0 < 0.05
    with pytest.raises(ValueError):
        port.timeout = -1


def test_read_available_takes_what_arrived_in_one_call(pair):
    port, peer = pair
    assert port.in_waiting == 0
    t0 = time.monotonic()
    assert read_available(port) == b""
    assert 0.15 < time.monotonic() - t0 < 1.0
    peer.sendall(b"x" * 3000)
    deadline = time.monotonic() + 1
    while port.in_waiting < 3000 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert port.in_waiting == 3000
    assert read_available(port) == b"x" * 3000
    assert port.in_waiting == 0


def test_the_devices_close_is_a_lost_device(pair):
    port, peer = pair
    peer.sendall(b"last")
    peer.close()
    assert port.read_available() == b"last"
    with pytest.raises(OSError, match="closed the connection"):
        port.read_available()


def test_the_recorders_tap_records_what_read_available_returned(pair):
    port, peer = pair
    out = io.StringIO()
    tap = SerialTap(port, RecordWriter(out, {"device": "t"}))
    peer.sendall(b"\x01\x02\x03")
    time.sleep(0.05)
    assert read_available(tap) == b"\x01\x02\x03"
    tap.write(b"\x09")
    assert peer.recv(10) == b"\x09"
    events = [json.loads(line) for line in out.getvalue().splitlines()[1:]]
    assert [e["ev"] for e in events] == ["rx", "tx"]
    assert [chunk_bytes(e) for e in events] == [b"\x01\x02\x03", b"\x09"]
