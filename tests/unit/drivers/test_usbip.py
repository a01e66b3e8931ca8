"""drivers/usbip.py (pyusb over USB/IP) against sims/usbip_server.py, through pyusb's own API as a
driver calls it; and the `lighthouse-usb` driver in-process against the simulated tracker."""

from __future__ import annotations

import errno
import struct
import threading
import time

import numpy as np
import pytest
import usb.core
import usb.util
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.usbip import UsbipBackend, UsbipError, device_list, parse_configuration
from lvmd.geometry import rotation
from sims.lighthouse_usb import EP_IMU, EP_LIGHT, PID, VID, TrackerGadget, lighthouse_usb_scenario, tracker_config
from sims.usbip_server import UsbipServer
from tests.support.links import RecordingLink, run_driver


@pytest.fixture
def served():
    gadget = TrackerGadget("1-1", 1, 2, tracker_config("LHR-TEST0001"))
    server = UsbipServer([gadget])
    yield server, gadget
    server.close()


def _device(server):
    dev = usb.core.find(idVendor=VID, idProduct=PID, backend=UsbipBackend(server.host, server.port))
    assert dev is not None
    return dev


def test_the_device_enumerates_with_its_descriptors(served):
    server, _ = served
    [exp] = device_list(server.host, server.port)
    assert (exp.busid, exp.id_vendor, exp.id_product, exp.devid) == ("1-1", VID, PID, 1 << 16 | 2)
    dev = _device(server)
    assert (dev.bus, dev.address, dev.bcdUSB, dev.bMaxPacketSize0) == (1, 2, 0x0200, 64)
    cfg = dev.get_active_configuration()
    eps = [(i.bInterfaceNumber, i.bInterfaceClass, e.bEndpointAddress, usb.util.endpoint_type(e.bmAttributes))
           for i in cfg for e in i]  # fmt: skip
    assert eps == [(0, 3, 0x81, usb.util.ENDPOINT_TYPE_INTR), (1, 3, 0x83, usb.util.ENDPOINT_TYPE_INTR),
                   (2, 3, 0x84, usb.util.ENDPOINT_TYPE_INTR)]  # fmt: skip
    assert list(cfg[(0, 0)].extra_descriptors)[:2] == [9, 0x21]  # the HID class descriptor


def test_control_transfers_both_ways(served):
    server, gadget = served
    dev = _device(server)
    head = bytes(dev.ctrl_transfer(0xA1, 0x01, 0x0310, 0, 64))
    assert head[0] == 0x10 and (head[1] << 8 | head[2]) == len(gadget.stream)
    first = bytes(dev.ctrl_transfer(0xA1, 0x01, 0x0311, 0, 64))
    assert first[0] == 0x11 and first[2 : 2 + first[1]] == gadget.stream[: first[1]]
    assert dev.ctrl_transfer(0x21, 0x09, 0x0304, 0, bytes([4, 1, 0, 0, 0])) == 5
    assert gadget.raw_mode and gadget.requests == [bytes([4, 1, 0, 0, 0])]
    with pytest.raises(usb.core.USBError):  # a request the device does not know stalls
        dev.ctrl_transfer(0xA1, 0x01, 0x0399, 0, 64)


def test_interrupt_reads_time_out_and_lose_nothing(served):
    server, gadget = served
    dev = _device(server)
    with pytest.raises(usb.core.USBTimeoutError):
        dev.read(EP_IMU, 64, 50)
    server.push(gadget, EP_IMU, b"\x20late")  # completes a transfer the timed-out read left in flight
    server.push(gadget, EP_LIGHT, b"\x28light")
    assert bytes(dev.read(EP_IMU, 64, 1000)) == b"\x20late"
    assert bytes(dev.read(EP_LIGHT, 64, 1000)) == b"\x28light"
    for k in range(60):  # faster than it is read: what overflows the device's queue is counted
        server.push(gadget, EP_IMU, bytes([0x20, k]))
    got = []
    with pytest.raises(usb.core.USBTimeoutError):
        while True:
            got.append(bytes(dev.read(EP_IMU, 64, 200))[1])
    assert got[0] == 0 and got == sorted(set(got)) and len(got) + gadget.dropped == 60


def test_an_unplugged_device_is_gone_until_plugged_again(served):
    server, gadget = served
    dev = _device(server)
    dev.ctrl_transfer(0xA1, 0x01, 0x0310, 0, 64)  # opens it
    server.unplug(gadget)
    with pytest.raises(usb.core.USBError) as e:
        dev.read(EP_IMU, 64, 1000)
    assert e.value.errno == errno.ENODEV
    assert device_list(server.host, server.port) == []
    server.plug(gadget)
    assert _device(server).idProduct == PID


def test_a_device_imported_once_is_busy(served):
    server, _ = served
    dev = _device(server)
    dev.ctrl_transfer(0xA1, 0x01, 0x0310, 0, 64)  # opens it
    with pytest.raises(usb.core.USBError):
        _device(server).ctrl_transfer(0xA1, 0x01, 0x0310, 0, 64)


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=9, max_size=120))
def test_a_configuration_descriptor_of_any_bytes_parses_or_says_why(raw):
    data = struct.pack("<BBHBBBBB", 9, 2, len(raw) + 9, 1, 1, 0, 0x80, 50) + raw
    try:
        cfg = parse_configuration(data)
    except (UsbipError, struct.error):
        return
    assert cfg.bNumInterfaces == len(cfg.interfaces)


def _radio_scenario(endpoint: str, seed: int):
    from sims.lighthouse_radio import lighthouse_radio_scenario

    return lighthouse_radio_scenario(endpoint, seed)


#: the SET_REPORTs each USB face must get: light on, then raw mode 1 once the tracker sent
#: Lighthouse 2 light in its default format; through a dongle, the radio's set-up, then raw mode 1
#: once its raw-mode-0 pulses showed no sync flash
FACES = {
    "usb": (lighthouse_usb_scenario, [bytes([4, 0, 0, 0, 0]), bytes([7, 3, 0, 0, 0]), bytes([4, 1, 0, 0, 0])]),
    "radio": (_radio_scenario, None),
}


@pytest.mark.parametrize("face", sorted(FACES))
def test_the_driver_reads_a_simulated_tracker_as_a_real_one(face):
    """In-process: the driver's angles of each photodiode agree with the simulated truth within
    their covariance (the site carries the stations' calibration and the jitter's σ)."""
    from drivers.lighthouse_usb import LighthouseUsbDriver
    from drivers.lighthouse_watchman import RF_INIT, RF_RAW_MODE_1
    from lvmd.siteload import site_from_document

    scenario, requests = FACES[face]
    doc, sim, _ = scenario("tcp/127.0.0.1:1", seed=3)
    stop = threading.Event()
    th = threading.Thread(target=sim.run, args=(stop, 30.0), daemon=True)
    th.start()
    try:
        site = site_from_document(doc, "test")
        link = RecordingLink()
        run_driver(LighthouseUsbDriver(site.devices["tracker-1"], site, link), 4.0)
    finally:
        stop.set()
        sim.server.close()
    assert sim.gadget.requests == (requests or [*RF_INIT, RF_RAW_MODE_1])
    stations = {f"lh2-{s.channel}": s for s in sim.stations}
    z = []
    for o in link.obs:
        if o.kind != "angles":
            continue
        s = stations[o.sensor]
        k = int(o.target.split(":")[1])  # the modelPoints index: the driver applied the channelMap
        d = (sim.world[k] - s.position) @ rotation(*s.angles)
        d /= np.linalg.norm(d)
        r = np.array([o.values["theta"] - np.arctan2(d[1], d[0]), o.values["phi"] - np.arcsin(d[2])])
        z.append(r / np.sqrt(np.diag(o.cov)))
    z = np.array(z)
    assert len(z) > 2000 and not any(o.flags for o in link.obs)
    assert np.all(np.abs(z.mean(0)) < 4 / np.sqrt(len(z)) + 0.05), (z.mean(0), dict(link.counters))
    assert np.all(np.abs(z.std(0) - 1) < 0.1), (z.std(0), np.sort(np.abs(z).max(1))[-5:], dict(link.counters))
    assert link.counters.get("unmapped_sensor", 0) == 0 and link.counters.get("not_invertible", 0) == 0
    if face == "radio":  # every packet read: raw mode 0's pulses, then raw mode 1's items
        assert link.counters["radio_packets"] > 1000 and link.counters.get("radio_problems", 0) == 0, link.counters
