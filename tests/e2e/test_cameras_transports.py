"""IR cameras over their transports: a Wii Remote over a HID report stream and a PixArt module over
serial (a pty): the acknowledged IR initialisation, the reasons a camera cannot be used, honest
angles, replug (report vectors and fuzzing: tests/unit/drivers/test_cameras.py)."""

from __future__ import annotations

import os
import threading
import time

import numpy as np

from drivers.pixart_serial import PixartSerialDriver
from drivers.wiimote import WiimoteDriver
from lvmd.sensors.camera import CameraModel
from lvmd.site import parse_site
from sims.pixart_serial import PixartSerialSimulator
from sims.transport import PtyPort
from sims.wiimote import WiimoteCamera, WiimoteSimulator
from tests.support.links import RecordingLink, run_driver


def test_wiimote_replug():
    """The report stream goes away for 1 s (the remote out of range): the driver reports the loss,
    reconnects, initialises the camera again and measures within 2 s of its return."""
    M = np.array([0.2, 0.1, 1.0])
    site, C, R = _site("hidstream://127.0.0.1:1")
    cam = WiimoteCamera(C, R, CameraModel.from_params(CAM_P), lambda t: M, false_blob=0.0, seed=5)
    sim = WiimoteSimulator(cam)
    sim.plug()
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop,), kwargs={"duration_s": 12}, daemon=True)
    th.start()
    site.devices["wii-1"].transport = sim.url
    link = RecordingLink()
    drv = WiimoteDriver(site.devices["wii-1"], site, link)
    s2 = threading.Event()
    t2 = threading.Thread(target=drv.run, args=(s2,), daemon=True)
    t2.start()
    time.sleep(2.0)
    sim.unplug()
    time.sleep(1.0)
    sim.plug()
    time.sleep(3.0)
    s2.set()
    t2.join(5)
    stop.set()
    th.join(3)
    assert [up for up, _ in link.states][:3] == [True, False, True]
    ts = np.sort([o.t_host_ns for o in link.obs]) / 1e9
    gap = float(np.max(np.diff(ts)))
    print(f"wiimote: longest gap {gap:.2f} s for a 1.0 s outage")
    assert gap < 1.0 + 2.0


CAM_P = {"size": [1024, 768], "f": [1236.0, 1236.0], "c": [512.0, 384.0], "k": [-0.05, 0.01, 0.0, 0.0, 0.0],
         "sigma_px": 0.5}


def _look_at(C, target):
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross([0, 0, 1.0], z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _angles_of(R):
    return [float(np.arctan2(-R[1, 2], R[2, 2])), float(np.arcsin(R[0, 2])), float(np.arctan2(-R[0, 1], R[0, 0]))]


def _site(transport, driver="wiimote", target="M", mode="extended"):
    C = np.array([0.0, -3.0, 2.5])
    R = _look_at(C, [0, 0, 1])
    doc = {"site": {"name": "cams", "epoch_window_s": 0.012},
           "sensor": [{"id": "cam-1", "kind": "angles", "position": list(C), "rotation": _angles_of(R),
                       "sigma": {"theta": 1e-3, "phi": 1e-3}, "camera": CAM_P}],
           "device": [{"id": "wii-1", "driver": driver, "transport": transport, "sensor": "cam-1",
                       "target": target, "ir_mode": mode}]}
    return parse_site(doc), C, R


def _honest(link, site, C, R, M):
    s = site.sensors["cam-1"]
    loc = s.R.T @ (M - C)
    th, ph = np.arctan2(loc[1], loc[0]), np.arctan2(loc[2], np.hypot(loc[0], loc[1]))
    e = [np.array([np.angle(np.exp(1j * (o.values["theta"] - th))), o.values["phi"] - ph]) for o in link.obs]
    return np.mean([x @ np.linalg.solve(o.cov, x) for x, o in zip(e, link.obs)])


def test_wiimote_initialises_with_acks_and_is_honest():
    M = np.array([0.2, 0.1, 1.0])
    for mode in ("extended", "basic", "full"):
        site, C, R = _site("hidstream://127.0.0.1:1", mode=mode)
        cam = WiimoteCamera(C, R, CameraModel.from_params(CAM_P), lambda t: M, false_blob=0.0, seed=3)
        sim = WiimoteSimulator(cam)
        sim.plug()
        stop = threading.Event()
        th = threading.Thread(target=sim.run, args=(stop,), kwargs={"duration_s": 6}, daemon=True)
        th.start()
        site.devices["wii-1"].transport = sim.url
        link = RecordingLink()
        run_driver(WiimoteDriver(site.devices["wii-1"], site, link), 2.5)
        stop.set()
        th.join(3)
        assert sim.stats["acks"] == 8 and link.states[0][0]
        assert len(link.obs) > 150 and all(o.target == "M" for o in link.obs)
        nees = _honest(link, site, C, R, M)
        print(f"wiimote {mode}: {len(link.obs)} blobs, mean NEES {nees:.2f}")
        # χ²(2): mean 2; SE √(4/250) ≈ 0.13 (the driver adds the integer rounding's 1/12 px²)
        assert abs(nees - 2.0) < 0.4


def test_wiimote_says_why_it_cannot_be_used():
    site, C, R = _site("hidstream://127.0.0.1:1")
    link = RecordingLink()
    run_driver(WiimoteDriver(site.devices["wii-1"], site, link), 1.0)
    assert link.diags and link.diags[0][0] == "not_found"
    cam = WiimoteCamera(C, R, CameraModel.from_params(CAM_P), lambda t: np.zeros(3), seed=1)
    sim = WiimoteSimulator(cam, refuse_acks=True)
    sim.plug()
    stop = threading.Event()
    threading.Thread(target=sim.run, args=(stop,), kwargs={"duration_s": 5}, daemon=True).start()
    site.devices["wii-1"].transport = sim.url
    link = RecordingLink()
    run_driver(WiimoteDriver(site.devices["wii-1"], site, link), 2.5)
    stop.set()
    assert any(e == "ack_failed" for e, _ in link.diags) and not any(up for up, _ in link.states)
    # acknowledged but the marker is out of view: no IR reports are ever produced
    site2, C2, R2 = _site("hidstream://127.0.0.1:1")
    link2 = RecordingLink()
    cam2 = WiimoteCamera(C2, R2, CameraModel.from_params(CAM_P), lambda t: C2 - 5 * R2[:, 2], false_blob=0.0, seed=2)
    sim2 = WiimoteSimulator(cam2)
    sim2.plug()
    stop2 = threading.Event()
    threading.Thread(target=sim2.run, args=(stop2,), kwargs={"duration_s": 5}, daemon=True).start()
    site2.devices["wii-1"].transport = sim2.url
    run_driver(WiimoteDriver(site2.devices["wii-1"], site2, link2), 3.0)
    stop2.set()
    assert link2.obs == [] and link2.counters.get("ir_reports", 0) > 0   # reports, but no blob in them


def test_pixart_serial_over_a_pty_with_replug(tmp_path):
    M = np.array([-0.1, 0.2, 1.1])
    port = PtyPort(os.path.join(tmp_path, "pixart"))
    site, C, R = _site(port.link_path, driver="pixart-serial")
    cam = WiimoteCamera(C, R, CameraModel.from_params(CAM_P), lambda t: M, false_blob=0.0, seed=4)
    sim = PixartSerialSimulator(cam, port, corrupt=0.01)
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop,), kwargs={"duration_s": 10}, daemon=True)
    th.start()
    time.sleep(0.2)
    link = RecordingLink()
    drv = PixartSerialDriver(site.devices["wii-1"], site, link)
    s2 = threading.Event()
    t2 = threading.Thread(target=drv.run, args=(s2,), daemon=True)
    t2.start()
    time.sleep(2.5)
    port.unplug()
    time.sleep(1.0)
    port.plug()
    time.sleep(2.5)
    s2.set()
    t2.join(5)
    stop.set()
    th.join(3)
    assert [up for up, _ in link.states][:3] == [True, False, True]
    assert link.counters.get("bad_crc", 0) > 0
    nees = _honest(link, site, C, R, M)
    print(f"pixart-serial: {len(link.obs)} blobs, mean NEES {nees:.2f}")
    assert len(link.obs) > 300 and abs(nees - 2.0) < 0.4
    ts = np.sort([o.t_host_ns for o in link.obs]) / 1e9
    assert np.max(np.diff(ts)) < 1.0 + 2.0
