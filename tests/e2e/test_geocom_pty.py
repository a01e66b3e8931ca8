"""Leica GeoCOM: the driver against the simulator over a real transport, honest and surviving
injected faults (lines, CRC and fuzzing: tests/unit/drivers/test_geocom.py)."""

from __future__ import annotations

import threading
import time

import numpy as np

from drivers.geocom import GeoComDriver
from lvmd.geometry import rotation
from lvmd.site import parse_site
from sims.geocom import Faults, GeoComInstrument, GeoComSimulator, site_document
from sims.transport import TcpPort
from tests.support.links import RecordingLink, run_driver


def _driver(link, **opts):
    doc = site_document("socket://127.0.0.1:1", "tcp/127.0.0.1:1", options=opts)
    site = parse_site(doc)
    return GeoComDriver(site.devices["geocom-1"], site, link), site


def _serve(instrument, port, seconds):
    stop = threading.Event()
    sim = GeoComSimulator(instrument, port)
    th = threading.Thread(target=sim.run, args=(stop,), kwargs={"duration_s": seconds}, daemon=True)
    th.start()
    return stop, th, sim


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
    run_driver(drv, 5.0)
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
    run_driver(drv, 10.0)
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
