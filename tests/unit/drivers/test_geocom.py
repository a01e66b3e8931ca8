"""Leica GeoCOM: hand-checked lines, CRC, fuzzing, and the driver against the simulator (TCP)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cricket import LineFramer
from drivers.geocom import GeoComDriver, GeoComError, crc16_arc, format_request, hz_v_to_angles, parse_reply
from lvmd.site import parse_site
from sims.geocom import site_document
from tests.support.links import RecordingLink


def test_request_lines():
    assert format_request(2108, None, (5000, 1)) == b"%R1Q,2108:5000,1\r\n"   # as OpenIndy sends it
    assert format_request(0, 7) == b"%R1Q,0,7:\r\n"
    line = format_request(2008, 12, (1, 1), crc=True).decode()
    head, body = line.strip().split(":")
    rpc, trid, crc = head.split(",")[1:]
    assert (rpc, trid, body) == ("2008", "12", "1,1")
    assert int(crc) == crc16_arc(b"%R1Q,2008,12:1,1")


def test_crc16_arc_check_value():
    assert crc16_arc(b"123456789") == 0xBB3D   # the CRC-16/ARC catalogue check value


def test_reply_lines():
    r = parse_reply(b"%R1P,0,5:0,1.5707963,1.4,3.25\r\n")
    assert (r.com_rc, r.trid, r.rc) == (0, 5, 0) and r.floats(3) == [1.5707963, 1.4, 3.25]
    short = parse_reply(b"%R1P,0,0:0")                  # ulyxes #18: a 2108 reply with no values
    assert short.values == [] and short.rc == 0
    with pytest.raises(GeoComError):
        short.floats(3)
    w = parse_reply(b"%R1P,0,9:1284,0.1,1.2,5.0")
    assert w.rc == 1284
    good = b"%R1P,0,3," + str(crc16_arc(b"%R1P,0,3:0,1.0")).encode() + b":0,1.0"
    assert parse_reply(good).crc is not None
    with pytest.raises(GeoComError, match="CRC"):
        parse_reply(b"%R1P,0,3,1:0,1.0")
    for bad in (b"%R1Q,0,3:0", b"garbage", b"%R1P,x,3:0", "%R1P,0,3:0,é".encode()):
        with pytest.raises(GeoComError):
            parse_reply(bad)


def test_angle_convention():
    # Hz is clockwise, V is the zenith angle: a target at local +y is at Hz = 270°, θ = +90°
    th, ph = hz_v_to_angles(np.radians(270.0), np.radians(80.0))
    assert th == pytest.approx(np.pi / 2) and ph == pytest.approx(np.radians(10.0))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_reply_parser(data):
    for line in LineFramer(1024).feed(data + b"\n"):
        try:
            parse_reply(line)
        except GeoComError:
            pass


class FakePort:
    """Bytes the instrument sends, in chunks; records what the driver writes."""

    def __init__(self, chunks):
        self.chunks = list(chunks)
        self.written = []

    @property
    def in_waiting(self):
        return len(self.chunks[0]) if self.chunks else 0

    def read(self, n):
        return self.chunks.pop(0) if self.chunks else b""

    def write(self, b):
        self.written.append(b)


def _driver(link, **opts):
    doc = site_document("socket://127.0.0.1:1", "tcp/127.0.0.1:1", options=opts)
    site = parse_site(doc)
    return GeoComDriver(site.devices["geocom-1"], site, link), site


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=80), max_size=8), st.integers(1, 40))
def test_fuzz_driver_resynchronises_on_the_right_transaction(garbage, cut):
    """Garbage, a late reply to an older request, then the awaited reply split anywhere: the
    driver returns the awaited reply and never raises."""
    link = RecordingLink()
    drv, _ = _driver(link, timeout_s=0.2)
    drv._trid = 41                                  # the next request gets id 42
    stream = b"".join(garbage) + b"\r\n%R1P,0,41:0,1.0,1.0,1.0\r\n" + b"%R1P,0,42:0,2.0,1.5,3.0\r\n"
    chunks = [stream[i:i + cut] for i in range(0, len(stream), cut)]
    r = drv.call(FakePort(chunks), LineFramer(1024), 2108, (100, 1))
    assert r is not None and r.trid == 42 and r.floats(3) == [2.0, 1.5, 3.0]
    assert link.counters.get("late_replies", 0) >= 1


class QuietPort(FakePort):
    """A FakePort whose empty read waits for the port's time-out, as pyserial's does."""

    def read(self, n):
        if not self.chunks:
            time.sleep(0.005)
            return b""
        return super().read(n)


def test_a_corrupted_reply_ends_its_request_once_the_port_is_quiet():
    """The instrument answers each request once: after a line with a bad CRC and a quiet port the
    request is over (counted `bad_replies`), not after `timeout_s`. It used to wait it out."""
    link = RecordingLink()
    drv, _ = _driver(link, timeout_s=2.0)
    drv._trid = 41
    t0 = time.monotonic()
    r = drv.call(QuietPort([b"%R1P,0,42,1:0,2.0,1.5,3.0\r\n"]), LineFramer(1024), 2108, (100, 1))
    took = time.monotonic() - t0
    assert r is None
    assert link.counters.get("parse_errors") == 1 and link.counters.get("bad_replies") == 1
    assert "timeouts" not in link.counters
    assert drv.BAD_REPLY_QUIET_S <= took < 0.5  # a quiet 20 ms, not the 2 s time-out


def test_the_awaited_reply_after_a_corrupted_line_is_still_taken():
    """A corrupted late reply of an older request, then the awaited one before the port is quiet."""
    link = RecordingLink()
    drv, _ = _driver(link, timeout_s=2.0)
    drv._trid = 41
    chunks = [b"%R1P,0,41,1:0,1.0,1.0,1.0\r\n", b"%R1P,0,42:0,2.0,1.5,3.0\r\n"]
    r = drv.call(QuietPort(chunks), LineFramer(1024), 2108, (100, 1))
    assert r is not None and r.trid == 42 and r.floats(3) == [2.0, 1.5, 3.0]
    assert "bad_replies" not in link.counters
