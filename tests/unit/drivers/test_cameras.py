"""IR cameras: Wii Remote over a HID report stream and a PixArt module over serial (a pty).
Report vectors, fuzzing, the acknowledged IR initialisation, the reasons a camera cannot be
used, honest angles, and blobs from several cameras fused into markers."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.pixart import decode_basic, decode_extended, decode_full
from drivers.pixart_serial import FrameFramer, crc8
from drivers.wiimote import ir_blobs, write_register
from sims.wiimote import pack_basic, pack_extended, pack_full


def test_extended_block_vector():
    # one blob at (x, y) = (0x2A5, 0x1C3), size 3, in slot 0; the other slots empty (FF FF FF)
    data = bytes([0xA5, 0xC3, (0x1 << 6) | (0x2 << 4) | 3]) + b"\xff" * 9
    (b,) = decode_extended(data)
    assert (b.slot, b.x, b.y, b.size) == (0, 0x2A5, 0x1C3, 3)
    assert pack_extended([(0, 0x2A5, 0x1C3, 3)]) == data


def test_basic_and_full_round_trip():
    blobs = [(0, 100, 200, 2), (1, 1000, 700, 4), (3, 5, 6, 1)]
    got = [(b.slot, b.x, b.y) for b in decode_basic(pack_basic(blobs))]
    assert got == [(s, x, y) for s, x, y, _ in blobs]
    got = [(b.slot, b.x, b.y, b.size) for b in decode_full(pack_full(blobs))]
    assert got == blobs


def test_input_report_layouts():
    blobs = [(0, 100, 200, 2), (2, 300, 400, 5)]
    r36 = bytes([0x36, 0, 0]) + pack_basic(blobs) + b"\0" * 9
    r33 = bytes([0x33, 0, 0, 0x80, 0x80, 0x9A]) + pack_extended(blobs)
    full = pack_full(blobs)
    for rep in (r36, r33):
        assert [(b.slot, b.x, b.y) for b in ir_blobs(rep, {})] == [(0, 100, 200), (2, 300, 400)]
    half = {}
    assert ir_blobs(bytes([0x3E, 0, 0, 0]) + full[:18], half) == []
    assert [(b.slot, b.x, b.y, b.size) for b in ir_blobs(bytes([0x3F, 0, 0, 0]) + full[18:], half)] == blobs
    assert ir_blobs(bytes([0x30, 0, 0]), {}) is None       # buttons only: not an IR report


def test_register_write_report():
    assert write_register(0xB00033, b"\x03") == bytes([0x16, 0x04, 0xB0, 0x00, 0x33, 0x01, 0x03]) + b"\0" * 15


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=40))
def test_fuzz_reports(report):
    try:
        blobs = ir_blobs(report, {})
    except ValueError:
        return
    for b in blobs or []:
        assert 0 <= b.x < 1024 and 0 <= b.y < 768


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.integers(1, 30))
def test_fuzz_serial_framer_resynchronises(garbage, cut):
    body = bytes([7]) + (123456).to_bytes(4, "little") + pack_extended([(0, 10, 20, 1)])
    frame = b"\xa5\x5a" + body + bytes([crc8(body)])
    f = FrameFramer()
    stream = garbage + frame
    got = []
    for i in range(0, len(stream), cut):
        got += f.feed(stream[i:i + cut])
    assert (7, 123456, body[5:]) in got
