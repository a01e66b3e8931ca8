"""Leica emScon: the driver against the simulator over TCP, honest and surviving faults (packet
bytes and framer fuzzing: tests/unit/drivers/test_emscon.py)."""

from __future__ import annotations

import threading

import numpy as np

from drivers.emscon import (
    EmsconDriver,
)
from lvmd.geometry import rotation
from lvmd.site import parse_site
from sims.emscon import EmsconSimulator, Tracker, TrackerFaults
from sims.geocom import site_document
from sims.transport import TcpPort
from tests.support.emscon_site import as_emscon
from tests.support.links import RecordingLink, run_driver


def _setup(faults, seed, X=np.array([4.0, 3.0, 1.2])):
    pos, R = np.array([0.0, 0.0, 1.5]), rotation(0, 0, 0.3)
    port = TcpPort()
    port.plug()
    sim = EmsconSimulator(Tracker(pos, R, lambda t: X, seed=seed, faults=faults), port)
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop,), daemon=True)
    th.start()
    doc = site_document(port.url, "tcp/127.0.0.1:1")
    as_emscon(doc, rate_hz=40.0, timeout_s=0.3)
    site = parse_site(doc)
    link = RecordingLink()
    drv = EmsconDriver(site.devices["geocom-1"], site, link)
    return stop, th, drv, link, sim, (pos, R, X)


def test_driver_against_simulator_is_honest():
    stop, th, drv, link, _, (pos, R, X) = _setup(TrackerFaults(), 5)
    run_driver(drv, 4.0)
    stop.set()
    th.join(3)
    assert link.states[0][0] is True
    loc = R.T @ (X - pos)
    truth = np.array([np.linalg.norm(loc), np.arctan2(loc[1], loc[0]), np.arcsin(loc[2] / np.linalg.norm(loc))])
    nees = [(o.vector() - truth) @ np.linalg.solve(o.cov, o.vector() - truth) for o in link.obs]
    assert len(nees) > 80
    assert abs(np.mean(nees) - 3) < 0.75          # SE √(6/n) ≈ 0.25 for n ≈ 100
    assert link.obs[0].raw["emscon"]["dTemperature"] == 20.5
    (status,) = [f for e, f in link.diags if e == "tracker_system_status"]      # asked every 5 s, said on change
    assert status["serial"] == 123456


def test_driver_survives_faults():
    f = TrackerFaults(busy=0.1, truncated=0.05, garbage=0.05, drop=0.03, unsolicited=0.1)
    stop, th, drv, link, sim, _ = _setup(f, 6)
    run_driver(drv, 8.0)
    stop.set()
    th.join(3)
    c = link.counters
    # a truncated measurement is dropped as cut as soon as it is seen to be (not after timeout_s)
    assert c.get("busy", 0) > 0 and c.get("garbage", 0) > 0 and c.get("cut_packets", 0) > 0
    assert any(e == "tracker_status" for e, _ in link.diags)
    assert sum(1 for up, _ in link.states if up) >= 2 and sim.stats["dropped"] >= 1
    assert len(link.obs) > 60
    assert all(np.isfinite(o.vector()).all() for o in link.obs)
