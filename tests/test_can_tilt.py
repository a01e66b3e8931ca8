"""CAN inclinometers (CiA 410, Bosch MM7.10) through python-can's socketcand interface against the
simulator's socketcand server: frame vectors, fuzzing, honest tilt, NMT start, EMCY, replug."""

from __future__ import annotations

import math
import threading
import time

import can
import numpy as np
from hypothesis import given, settings, strategies as st

from drivers.cia410 import CiA410Driver, decode_tpdo1
from drivers.mm7 import MM7Driver, decode, tilt_from_gravity
from lvmd.site import parse_site
from sims.inclinometers import TiltMotion, TiltSimulator
from sims.socketcand import SocketcandServer
from tests.conftest import RecordingLink


def test_cia410_tpdo_vector():
    # slope long16 = +150 (1.50°), lateral16 = −25 (−0.25°), resolution 0.01°
    lon, lat = decode_tpdo1(bytes.fromhex("9600e7ff"), 0.01)
    assert lon == math.radians(1.50) and abs(lat - math.radians(-0.25)) < 1e-15


def test_mm7_frame_vector():
    # rate raw 32768 → 32768·0.005 − 163.84 = 0.0 °/s; acc raw 32768 → 32768·0.000127465 − 4.1768
    # = 4.17677312 − 4.1768 = −2.688e−5 g; counter 5; temperature byte 75 → 25 °C
    raw = 32768 | (75 << 24) | (32768 << 32) | (5 << 48)
    f = decode(raw.to_bytes(8, "little"))
    assert f["rate"] == 0.0 and abs(f["acc"] - (-2.688e-5)) < 1e-9 and f["counter"] == 5 and f["temp_C"] == 25


def test_tilt_from_gravity_inverts_the_forward_model():
    for roll, pitch in ((0.0, 0.0), (0.3, -0.2), (-0.1, 0.4)):
        g = np.array([-math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch)])
        r, p, cov = tilt_from_gravity(g, 0.002)
        assert abs(r - roll) < 1e-12 and abs(p - pitch) < 1e-12
        assert np.all(np.linalg.eigvalsh(cov) > 0)


SITE = {"site": {"name": "tilt"},
        "sensor": [{"id": "incl-1", "kind": "tilt", "position": [0, 0, 0],
                    "inclinometer": {"sigma_rad": math.radians(0.01)}},
                   {"id": "imu-1", "kind": "tilt", "position": [0, 0, 0], "imu": {"sigma_g": 0.002}}],
        "device": [{"id": "cia", "driver": "cia410", "transport": "virtual://x", "sensor": "incl-1", "node_id": 16},
                   {"id": "mm7", "driver": "mm7", "transport": "virtual://x", "sensor": "imu-1"}]}


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_fuzz_frame_handlers_never_raise_unexpectedly(cid, data):
    site = parse_site(SITE)
    for cls, dev in ((CiA410Driver, "cia"), (MM7Driver, "mm7")):
        link = RecordingLink()
        drv = cls(site.devices[dev], site, link)
        try:
            drv.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=False), 1)
        except ValueError:
            pass  # the CAN loop counts and reports these as bad frames
        for o in link.obs:
            assert np.all(np.isfinite(o.vector())) and np.all(np.isfinite(o.cov))


def _start_sim(**kw):
    srv = SocketcandServer()
    srv.plug()
    sim = TiltSimulator(srv, motion=TiltMotion(amp_rad=(0.0, 0.0)), **kw)
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop,), kwargs={"duration_s": 20}, daemon=True)
    th.start()
    doc = {**SITE, "device": [{**d, "transport": srv.url} for d in SITE["device"]]}
    return stop, th, sim, parse_site(doc)


def _drive(cls, site, dev):
    link = RecordingLink()
    drv = cls(site.devices[dev], site, link)
    stop = threading.Event()
    th = threading.Thread(target=drv.run, args=(stop,), daemon=True)
    th.start()
    return link, stop, th


def test_tilt_drivers_over_socketcand_are_honest():
    """A still probe at zero tilt: mean NEES of (roll, pitch) ≈ 2 (χ²(2)), ±0.35 for ≥ 300 samples
    (SE √(4/300) = 0.12); the CiA 410 node is started by the driver's NMT command."""
    stop, th, sim, site = _start_sim()
    runs = {d: _drive(cls, site, d) for d, cls in (("cia", CiA410Driver), ("mm7", MM7Driver))}
    time.sleep(5.0)
    for link, s, t in runs.values():
        s.set()
        t.join(12)
    stop.set()
    th.join(3)
    for dev, (link, _, _) in runs.items():
        v = [o.vector() @ np.linalg.solve(o.cov, o.vector()) for o in link.obs]
        print(f"{dev}: {len(v)} tilt observations, mean NEES {np.mean(v):.3f}")
        assert len(v) >= 300 and abs(np.mean(v) - 2.0) < 0.35
    cia_diags = [f.get("state") for e, f in runs["cia"][0].diags if e == "nmt_state"]
    assert cia_diags[:2] == ["pre-operational", "operational"]


def test_replug_and_emcy():
    """The CAN server goes away for 1.5 s (a cable pulled): both drivers report the loss and
    measure again within 2 s of its return; an EMCY frame becomes a diag event."""
    stop, th, sim, site = _start_sim(unplug=[(3.0, 1.5)])
    runs = {d: _drive(cls, site, d) for d, cls in (("cia", CiA410Driver), ("mm7", MM7Driver))}
    time.sleep(2.0)
    cid, data = sim.cia.emcy()
    sim.server.frame(cid, data, time.time())
    time.sleep(6.0)
    for link, s, t in runs.values():
        s.set()
        t.join(12)
    stop.set()
    th.join(3)
    for dev, (link, _, _) in runs.items():
        assert [up for up, _ in link.states][:3] == [True, False, True], (dev, link.states)
        ts = np.array(sorted(o.t_ns for o in link.obs)) / 1e9
        gap = np.max(np.diff(ts))
        print(f"{dev}: longest gap {gap:.2f} s for a 1.5 s unplug")
        assert gap < 1.5 + 2.0
    assert any(e == "emcy" for e, _ in runs["cia"][0].diags)
