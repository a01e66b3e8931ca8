"""CAN inclinometers (CiA 410, Bosch MM7.10) through python-can's socketcand interface against the
simulator's socketcand server: honest tilt, NMT start, EMCY, replug (frame vectors and fuzzing:
tests/unit/drivers/test_can_tilt.py)."""

from __future__ import annotations

import threading
import time

import numpy as np

from drivers.cia410 import CiA410Driver
from drivers.mm7 import MM7Driver
from lvmd.site import parse_site
from sims.inclinometers import TiltMotion, TiltSimulator
from sims.socketcand import SocketcandServer
from tests.support.links import RecordingLink
from tests.support.tilt_site import SITE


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
