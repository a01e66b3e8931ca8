"""R-LAT receiver over CAN through socketcand (docs/protocols/rlat-can.md): transmitter
identification by period, honest angles, unplug and replug, and the whole chain to a fused probe
tip (frame vectors and fuzzing: tests/unit/drivers/test_rlat_can.py)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from drivers.rlat_can import RlatCanDriver
from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import EpochBuilder
from lvmd.site import parse_site
from sims.rlat import RlatSimulator, default_network, site_document
from sims.socketcand import SocketcandServer
from tests.support.links import RecordingLink


def _run(seconds, occlusion=0.0, unplug=None):
    net = default_network(occlusion=occlusion)
    srv = SocketcandServer()
    srv.plug()
    sim = RlatSimulator(net, srv, unplug=unplug)
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop,), kwargs={"duration_s": seconds + 3}, daemon=True)
    th.start()
    site = parse_site(site_document(net, srv.url, "tcp/127.0.0.1:1"))
    link = RecordingLink()
    drv = RlatCanDriver(site.devices["rlat-1"], site, link)
    s2 = threading.Event()
    t = threading.Thread(target=drv.run, args=(s2,), daemon=True)
    t.start()
    time.sleep(seconds)
    s2.set()
    t.join(12)
    stop.set()
    th.join(3)
    return net, site, link


def test_angles_are_honest_and_every_transmitter_is_found():
    """Every (transmitter, photodiode) pair locks by period; the angles' NEES averages 2 (χ²(2)),
    ±0.5 per pair (SE √(4/n) ≈ 0.13 for n ≈ 200)."""
    net, site, link = _run(5.0, occlusion=0.01)
    truth = net.truth()
    by = {}
    for o in link.obs:
        s = site.sensors[o.sensor]
        loc = s.R.T @ (truth[o.target] - s.position)
        e = np.array([math.remainder(o.values["theta"] - math.atan2(loc[1], loc[0]), 2 * math.pi),
                      o.values["phi"] - math.asin(loc[2] / np.linalg.norm(loc))])
        by.setdefault((o.sensor, o.target), []).append(e @ np.linalg.solve(o.cov, e))
    assert len(by) == 8, sorted(by)
    for k, v in sorted(by.items()):
        print(k, len(v), round(float(np.mean(v)), 3))
        assert len(v) > 120 and abs(np.mean(v) - 2.0) < 0.5


def test_chain_to_probe_tip():
    """Angles from four transmitters → cooperative GLS → A, B and V (book eq. 3.6) within 4σ."""
    net, site, link = _run(3.0)
    b = EpochBuilder(site)
    epochs = []
    for o in sorted(link.obs, key=lambda o: o.t_ns):
        epochs += b.add(o)
    epochs += b.flush()
    pts = [p for r in fuse_epochs(site, epochs) for p in r.points if p.x is not None and p.n_obs >= 6]
    assert len(pts) > 50
    truth = net.truth()
    d2 = [(p.x - truth[p.target]) @ np.linalg.solve(p.cov, p.x - truth[p.target]) for p in pts]
    assert np.mean(d2) < 4.0 and np.percentile(d2, 95) < 16.0


def test_unplug_and_replug():
    net, site, link = _run(7.0, unplug=[(3.0, 1.0)])
    assert [up for up, _ in link.states][:3] == [True, False, True]
    ts = np.sort([o.t_host_ns for o in link.obs]) / 1e9
    gap = float(np.max(np.diff(ts)))
    print(f"longest observation gap {gap:.2f} s for a 1.0 s unplug")
    assert gap < 1.0 + 2.0
