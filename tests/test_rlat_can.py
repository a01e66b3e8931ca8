"""R-LAT receiver over CAN (docs/protocols/rlat-can.md): frame vectors, fuzzing, transmitter
identification by period, honest angles, and the whole chain to a fused probe tip."""

from __future__ import annotations

import math
import threading
import time

import can
import numpy as np
from hypothesis import given, settings, strategies as st

from drivers.rlat_can import RlatCanDriver, decode_pulse
from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import EpochBuilder
from lvmd.site import parse_site
from sims.rlat import RlatSimulator, default_network, site_document
from sims.socketcand import SocketcandServer
from tests.conftest import RecordingLink


def test_pulse_frame_vector():
    # diode 1, fan (kind 1), sequence 9; width 48 ticks (2 µs); timestamp 0x0102030405 ticks
    ev = decode_pulse(bytes([0x95, 0x30, 0x00, 0x05, 0x04, 0x03, 0x02, 0x01]))
    assert (ev.diode, ev.kind, ev.seq, ev.width_ticks, ev.ticks) == (1, 1, 9, 48, 0x0102030405)


def _site():
    return parse_site(site_document(default_network(), "socketcand://127.0.0.1:1/can0", "tcp/127.0.0.1:1"))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), max_size=40))
def test_fuzz_handler(frames):
    site = _site()
    link = RecordingLink()
    drv = RlatCanDriver(site.devices["rlat-1"], site, link)
    for cid, data in frames:
        try:
            drv.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=False), 1)
        except ValueError:
            pass  # counted and reported by the CAN loop
    assert all(np.all(np.isfinite(o.cov)) for o in link.obs)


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
