"""Recording and replay (issue 5 item 6): the replay transports behave like the devices' ports,
and a live simulated session recorded by `lvmd record` replays through the drivers to the same
observations, disconnects included, published on zenoh as live."""

from __future__ import annotations

import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.recording import read_recording
from drivers.replay import ReplayEnded, ReplayIO

T0 = 1_797_000_000_000_000_000


def _events():
    ms = 1_000_000
    return [{"t": T0, "ev": "open", "kind": "serial", "url": "x"},
            {"t": T0 + 1 * ms, "ev": "tx", "data": "4720"},
            {"t": T0 + 2 * ms, "ev": "rx", "data": b"ab".hex()},
            {"t": T0 + 3 * ms, "ev": "rx", "data": b"cd".hex()},
            {"t": T0 + 500 * ms, "ev": "rx", "data": b"ef".hex()},
            {"t": T0 + 900 * ms, "ev": "error", "error": "device reports readiness to read but returned no data"},
            {"t": T0 + 901 * ms, "ev": "close"},
            {"t": T0 + 1400 * ms, "ev": "open_failed", "kind": "serial", "error": "[Errno 2] No such file"},
            {"t": T0 + 1900 * ms, "ev": "open", "kind": "serial", "url": "x"},
            {"t": T0 + 1950 * ms, "ev": "rx", "data": b"gh".hex()},
            {"t": T0 + 2000 * ms, "ev": "close"}]


def test_replayed_serial_port_behaves_like_the_live_one():
    stop = threading.Event()
    rio = ReplayIO(_events(), stop)
    port = rio.open("serial", None, "x", timeout=0.1)
    assert rio.now_ns() == T0
    assert port.in_waiting == 0                    # nothing due yet
    assert port.read(1) == b"a" and rio.now_ns() == T0 + 2_000_000
    assert rio.wait(stop, 0.002) is False          # the driver waits 2 ms: "cd" is then due as well
    assert port.in_waiting == 3
    assert port.read(10) == b"bcd"                 # pyserial returns what is due in one read
    assert port.read(10) == b"" and rio.now_ns() == T0 + 104_000_000     # a 0.1 s time-out, as live
    for _ in range(3):
        port.read(10)
    assert port.read(10) == b"ef" and rio.now_ns() == T0 + 500_000_000
    with pytest.raises(OSError, match="readiness"):
        while True:
            port.read(10)
    port.close()
    with pytest.raises(OSError, match="No such file"):
        rio.open("serial", None, "x")
    port = rio.open("serial", None, "x", timeout=0.1)
    assert port.read(2) == b"gh"
    with pytest.raises(ReplayEnded):
        port.read(2)
    assert stop.is_set()


def test_a_bad_recording_is_refused_with_file_and_line(tmp_path):
    p = tmp_path / "d.rec.jsonl"
    p.write_text('{"format": "lvm.rec/1", "device": "d"}\n{"t": 1, "ev": "rx", "data": "00"}\n{"t": "x"}\n')
    with pytest.raises(ValueError, match=r"d.rec.jsonl:3"):
        read_recording(str(p))
    p.write_text('{"format": "something else"}\n')
    with pytest.raises(ValueError, match="lvm.rec/1 or lvm.rec/2 header"):
        read_recording(str(p))
    p.write_text('{"format": "lvm.rec/1", "device": "d"}\n{"t": 1, "ev": "rx", "text": "G CF"}\n')
    with pytest.raises(ValueError, match=r"d.rec.jsonl:2: \"text\" chunks are lvm.rec/2"):
        read_recording(str(p))
    p.write_text('{"format": "lvm.rec/2", "device": "d"}\n{"t": 1, "ev": "rx", "text": "caf\\u00e9"}\n')
    with pytest.raises(ValueError, match=r"d.rec.jsonl:2: rx event without printable"):
        read_recording(str(p))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_a_chunk_is_stored_as_text_when_printable_and_read_back_byte_exact(data):
    from drivers.recording import chunk_bytes, chunk_fields
    fields = chunk_fields(data)
    printable = bool(data) and all(b in b"\t\r\n" or 0x20 <= b < 0x7F for b in data)
    assert ("text" in fields) == printable
    assert chunk_bytes(fields) == data


def test_a_text_recording_replays_like_its_hex_form():
    """The same session as text and as hex chunks: the same bytes, the same in_waiting counts."""
    from drivers.recording import chunk_fields
    hexed = [{"t": T0, "ev": "open", "kind": "serial", "url": "x"},
             {"t": T0 + 1000, "ev": "rx", "data": b"VR 3 ".hex()},
             {"t": T0 + 2000, "ev": "rx", "data": b"\x01\x02".hex()},
             {"t": T0 + 3000, "ev": "rx", "data": b"ok\r\n".hex()}]
    texted = [dict(e) for e in hexed]
    for e in texted[1:]:
        e.pop("data")
        e.update(chunk_fields(bytes.fromhex(next(h for h in hexed if h["t"] == e["t"])["data"])))
    assert "text" in texted[1] and "data" in texted[2] and "text" in texted[3]
    got = []
    for events in (hexed, texted):
        io = ReplayIO(events, threading.Event())
        port = io.open("serial", None, "x", timeout=0.01)
        io._advance(T0 + 3000)
        waiting = port.in_waiting
        got.append((waiting, port.read(waiting)))
    assert got[0] == got[1] == (11, b"VR 3 \x01\x02ok\r\n")
