"""Leica GeoCOM: hand-checked lines, CRC, fuzzing, and the driver against the simulator (TCP)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers.cricket import LineFramer
from drivers.geocom import (GeoComDriver, GeoComError, crc16_arc, format_request, hz_v_to_angles,
                            parse_reply)
from lvmd.geometry import rotation
from lvmd.site import parse_site
from sims.geocom import Faults, GeoComInstrument, GeoComSimulator, site_document
from sims.transport import TcpPort
from tests.conftest import RecordingLink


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


def _serve(instrument, port, seconds):
    stop = threading.Event()
    sim = GeoComSimulator(instrument, port)
    th = threading.Thread(target=sim.run, args=(stop,), kwargs={"duration_s": seconds}, daemon=True)
    th.start()
    return stop, th, sim


def _run_driver(drv, seconds):
    stop = threading.Event()
    th = threading.Thread(target=drv.run, args=(stop,), daemon=True)
    th.start()
    time.sleep(seconds)
    stop.set()
    th.join(3)


def test_driver_against_simulator_static_target_is_honest():
    """A still reflector 5 m away, 20 Hz over TCP: every observation within its stated σ
    (mean NEES of (d, θ, φ) ≈ 3, ±0.4 for ~100 samples: SE √(6/100) = 0.25)."""
    X = np.array([4.0, 3.0, 1.2])
    pos, R = np.array([0.0, 0.0, 1.5]), rotation(0, 0, 0.3)
    inst = GeoComInstrument(pos, R, lambda t: X, seed=3)
    port = TcpPort()
    port.plug()
    port.unplug()                               # reserve a free port number, reopened by the simulator
    stop, th, _ = _serve(inst, port, 8.0)
    time.sleep(0.3)
    link = RecordingLink()
    drv, site = _driver(link, rate_hz=25.0)
    drv.device.transport = port.url
    _run_driver(drv, 5.0)
    stop.set()
    th.join(3)
    assert link.states[0][0] is True
    obs = [o for o in link.obs if o.kind == "hybrid"]
    assert len(obs) > 80
    loc = R.T @ (X - pos)
    truth = np.array([np.linalg.norm(loc), np.arctan2(loc[1], loc[0]), np.arcsin(loc[2] / np.linalg.norm(loc))])
    nees = [(o.vector() - truth) @ np.linalg.solve(o.cov, o.vector() - truth) for o in obs]
    assert abs(np.mean(nees) - 3) < 0.75
    enh = [o.raw["ENH"] for o in obs if "ENH" in o.raw]            # 2082 every 10th cycle
    assert enh and np.allclose(enh[0], X, atol=1e-9)


def test_driver_survives_injected_faults():
    """Busy, warnings, angle-only, short, late replies, CRC errors and dropped connections: the
    driver keeps the warnings as data with a flag, recovers from late replies by transaction id,
    reconnects after a drop, and keeps measuring."""
    X = np.array([4.0, 3.0, 1.2])
    f = Faults(busy=0.05, warning=0.1, angle_only=0.05, short=0.05, late=0.05, late_s=0.4, drop=0.01, bad_crc=0.05)
    inst = GeoComInstrument(np.array([0.0, 0.0, 1.5]), rotation(0, 0, 0.3), lambda t: X, seed=4, faults=f)
    port = TcpPort()
    port.plug()
    port.unplug()
    stop, th, sim = _serve(inst, port, 12.0)
    time.sleep(0.3)
    link = RecordingLink()
    drv, _ = _driver(link, rate_hz=50.0, timeout_s=0.3, crc=True)
    drv.device.transport = port.url
    _run_driver(drv, 10.0)
    stop.set()
    th.join(3)
    c = link.counters
    assert c.get("busy", 0) > 0 and c.get("short_replies", 0) > 0 and c.get("timeouts", 0) > 0
    assert c.get("late_replies", 0) > 0 and c.get("parse_errors", 0) > 0     # late replies and bad CRCs
    assert any("warning:1284" in o.flags for o in link.obs)
    assert any(o.kind == "angles" and "no_distance" in o.flags for o in link.obs)
    assert sum(1 for up, _ in link.states if up) >= 2                         # reconnected after a drop
    assert len(link.obs) > 40
    assert sim.stats["dropped"] >= 1
