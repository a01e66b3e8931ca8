"""`lighthouse-usb`: SteamVR Lighthouse receivers over USB with pyusb (issue 31 item 2): the Vive
Tracker (28de:2022, 2018's 28de:2300), the Vive headset's light board (28de:2000) and the wired
Watchman (28de:2012), as libsurvive's src/driver_vive.c drives them.

Transports:
- `usb://28de:2300[/<serial>]`: libusb through pyusb's libusb1 backend, the first such device (or
  the one whose USB serial is `<serial>`); the kernel's usbhid is detached from its interfaces;
- `usbip://host:port[/<busid>]`: the same code through drivers/usbip.py's backend: a simulator
  (`lvmd sim --scenario lighthouse-usb`), or a device another host exports with `usbipd`.

At open, as libsurvive: GET_REPORT of feature 0x10 then of 0x11 until an empty answer (the
configuration, drivers/lighthouse_config.py), then SET_REPORT of feature `04 00 00 00 00` and
`07 03 00 00 00` (light on, verbose light reports); then every interrupt IN endpoint of the
configuration is read in a thread of its own. `read()` gives the configuration's feature answers
first, then the input reports in arrival order: the session feeds them to the same Receiver a
capture's replay uses, and a recording (`lvmd record`) holds the whole exchange.

When the device reports Lighthouse 2 light in its default format (report 0x27) the driver switches
it to raw mode 1 (`04 01 00 00 00`), as libsurvive does.

Radio devices: a Watchman dongle (28de:2101) with the wireless device paired to it, and the Index
controllers (28de:2102), get libsurvive's radio commands at open instead (lighthouse_watchman.RF_INIT:
the radio configured, raw mode 0) and send reports 0x23/0x24 on endpoint 0x81. Once their light
shows Lighthouse 2 (500 pulses, no sync flash) the driver sends raw mode 1
(`ff 87 06 01 01 00 02 00 00`, SET_REPORT 0x3ff) and tells the receiver, as a capture tells it.
"""

from __future__ import annotations

import queue
import threading
from typing import Any
from urllib.parse import urlparse

from drivers.base import Driver
from drivers.lighthouse_config import REPORT_CONFIG_READ, REPORT_CONFIG_READMODE, ConfigError, ConfigReader
from drivers.lighthouse_live import LiveDecoder
from drivers.lighthouse_receiver import Event, Imu, Receiver
from drivers.lighthouse_reports import REPORT_LIGHTCAP_V2
from drivers.lighthouse_watchman import RF_INIT, rf_setup
from drivers.options import Option, in_range
from lvmd.sensors.lighthouse_timing import TICK_HZ

VALVE = 0x28DE
RADIO_PIDS = (0x2101, 0x2102)  # a Watchman dongle, an Index controller
ENABLE_LIGHTHOUSE = (bytes([0x04, 0, 0, 0, 0]), bytes([0x07, 0x03, 0, 0, 0]))
RAW_MODE_1 = bytes([0x04, 0x01, 0, 0, 0])
MAX_CONFIG_READS = 2048  # 62 bytes each: far more than any device's configuration
READ_TIMEOUT_MS = 100
BATCH_REPORTS = 64
BATCH_S = 0.02  # the site's usual epoch window: a batch adds no more latency than an epoch


class UsbUnavailable(OSError):
    """No such USB device, or it cannot be opened."""


def _find(url: str):
    import usb.core

    u = urlparse(url)
    if u.scheme == "usb":
        vid, _, pid = u.netloc.partition(":")
        serial = u.path.strip("/") or None
        try:
            found = list(usb.core.find(find_all=True, idVendor=int(vid, 16), idProduct=int(pid, 16)) or [])
        except usb.core.NoBackendError as e:
            raise UsbUnavailable(f"no libusb backend for pyusb: {e}") from None
        if serial is not None:
            found = [d for d in found if _serial(d) == serial]
        if not found:
            raise UsbUnavailable(f"no USB device {vid}:{pid}{' with serial ' + serial if serial else ''}")
        return found[0]
    if u.scheme == "usbip":
        from drivers.usbip import UsbipBackend

        busid = u.path.strip("/") or None
        try:
            found = list(usb.core.find(find_all=True, backend=UsbipBackend(u.hostname or "127.0.0.1", u.port or 3240)))
        except OSError as e:
            raise UsbUnavailable(f"USB/IP server {u.netloc}: {e}") from None
        found = [d for d in found if busid is None or d._ctx.dev.exported.busid == busid]
        if not found:
            raise UsbUnavailable(f"USB/IP server {u.netloc} exports no device {busid or ''}".rstrip())
        return found[0]
    raise ValueError(f"transport {url!r}: expected usb://vid:pid[/serial] or usbip://host:port[/busid]")


def _serial(dev) -> str | None:
    import usb.util

    try:
        return usb.util.get_string(dev, dev.iSerialNumber) if dev.iSerialNumber else None
    except (OSError, ValueError):
        return None


class UsbReceiver:
    """One Lighthouse receiver opened with pyusb (module docstring): `read(timeout_s)` → a report
    (feature answers first, then input reports) or None; `write(report)`: a feature SET_REPORT."""

    def __init__(self, url: str) -> None:
        import usb.core

        self.dev = _find(url)
        self._q: queue.Queue = queue.Queue()
        self._closed = threading.Event()
        try:
            self._claim()
            for report in self._configuration():
                self._q.put(report)
            for report in RF_INIT if self.dev.idProduct in RADIO_PIDS else ENABLE_LIGHTHOUSE:
                self.write(report)
        except usb.core.USBError as e:
            self.close()
            raise UsbUnavailable(f"{url}: {e}") from None
        cfg = self.dev.get_active_configuration()
        self.endpoints = [(ep.bEndpointAddress, intf.bInterfaceNumber) for intf in cfg for ep in intf
                          if ep.bEndpointAddress & 0x80 and ep.bmAttributes & 3 == 3]  # fmt: skip
        self._threads = [threading.Thread(target=self._reader, args=(ep,), daemon=True, name=f"usb-ep{ep:02x}")
                         for ep, _ in self.endpoints]  # fmt: skip
        for t in self._threads:
            t.start()

    def _claim(self) -> None:
        import usb.core

        try:
            self.dev.get_active_configuration()
        except usb.core.USBError:
            self.dev.set_configuration()
        for intf in self.dev.get_active_configuration():
            n = intf.bInterfaceNumber
            try:
                if self.dev.is_kernel_driver_active(n):
                    self.dev.detach_kernel_driver(n)
            except (NotImplementedError, usb.core.USBError):
                pass

    def _configuration(self) -> list[bytes]:
        """The feature answers that carry the configuration (lighthouse_config's protocol)."""
        out = [self.get_feature(REPORT_CONFIG_READMODE)]
        for _ in range(MAX_CONFIG_READS):
            r = self.get_feature(REPORT_CONFIG_READ)
            out.append(r)
            if len(r) < 2 or r[1] == 0:
                break
        return out

    def get_feature(self, report_id: int) -> bytes:
        return bytes(self.dev.ctrl_transfer(0xA1, 0x01, 0x0300 | report_id, 0, 64, 1000))

    def write(self, report: bytes) -> None:
        self.dev.ctrl_transfer(0x21, 0x09, 0x0300 | report[0], 0, report, 1000)

    def _reader(self, ep: int) -> None:
        import usb.core

        while not self._closed.is_set():
            try:
                data = self.dev.read(ep, 64, READ_TIMEOUT_MS)
            except usb.core.USBTimeoutError:
                continue
            except (usb.core.USBError, OSError, ValueError) as e:
                if not self._closed.is_set():
                    self._q.put(OSError(f"endpoint {ep:02x}: {e}"))
                return
            if len(data):
                self._q.put(bytes(data))

    def read(self, timeout_s: float) -> bytes | None:
        try:
            item = self._q.get(timeout=timeout_s)
        except queue.Empty:
            return None
        if isinstance(item, Exception):
            raise item
        return item

    def close(self) -> None:
        import usb.util

        self._closed.set()
        for t in getattr(self, "_threads", []):
            t.join(timeout=1.0)
        usb.util.dispose_resources(self.dev)


class LighthouseUsbDriver(Driver):
    name = "lighthouse-usb"
    SILENCE_S = 2.0  # a tracker sends IMU reports every few ms, in the dark too
    clock_tick_s = 1.0 / TICK_HZ
    clock_wrap = 1 << 32
    #: fed with each new IMU sample's counter at its report's arrival: the light and IMU endpoints'
    #: reports arrive interleaved, so observations are not in device-time order
    clock_fed_by_driver = True
    declared_options = (Option("imu_every", int, 10, "a tilt observation every n-th IMU sample", in_range(1, 1000)),)

    def open(self) -> Any:
        return self.io.open("hid", UsbReceiver, self.device.transport)

    def session(self, t, stop: threading.Event) -> str:
        reader, rx = ConfigReader(), Receiver()
        decoder: LiveDecoder | None = None
        raw_mode = False
        last = self.io.monotonic()
        seen: dict[str, int] = {}
        while not stop.is_set():
            batch = self._batch(t)
            now = self.io.monotonic()
            if not batch:
                if now - last > self.SILENCE_S:
                    return f"no reports for {self.SILENCE_S} s"
                continue
            last = now
            events: list[Event] = []
            for r in batch:
                if decoder is None and r[0] in (REPORT_CONFIG_READMODE, REPORT_CONFIG_READ):
                    try:
                        done = reader.feed(r)
                    except ConfigError as e:
                        self.link.diag("bad_configuration", device=self.device.id, error=str(e))
                        return f"configuration unreadable: {e}"
                    if done:
                        rx.config = reader.device
                        decoder = LiveDecoder(self.site, rx.config, self.opt["imu_every"])
                        self.link.connected(True)
                        self.link.diag("configuration", device=self.device.id, serial=rx.config.serial,
                                       photodiodes=len(rx.config.points))  # fmt: skip
                    continue
                if r[0] == REPORT_LIGHTCAP_V2 and not raw_mode:
                    t.write(RAW_MODE_1)  # libsurvive's switch to the raw light reports
                    raw_mode = True
                events += rx.report(r)
                command = rx.radio_command()
                if command is not None:
                    t.write(command)
                    rx.control_request(rf_setup(command), command)
                    self.link.diag("radio_raw_mode_1", device=self.device.id)
            arrival = self.io.now_ns()
            for ev in events:
                if isinstance(ev, Imu):
                    self.clock_sample(ev.sample.timecode, arrival)
            if decoder is not None:
                for o in decoder.events(events, arrival):
                    self.link.observation(o)
            seen = self._count(seen, rx, decoder)
        return "stopped"

    def _batch(self, t) -> list[bytes]:
        """The reports of the next BATCH_S (the first waited for up to 0.1 s), at most
        BATCH_REPORTS: decoded together, the photodiodes' angles are one batched inversion per
        station (≈ 1.5 ms a call however many photodiodes: benchmarks/lighthouse_decode.py), not
        one per report."""
        r = t.read(0.1)
        if r is None:
            return []
        batch, until = [r], self.io.monotonic() + BATCH_S
        while len(batch) < BATCH_REPORTS:
            left = until - self.io.monotonic()
            r = t.read(left) if left > 0 else None
            if r is None:
                break
            batch.append(r)
        return batch

    def _count(self, seen: dict[str, int], rx: Receiver, decoder: LiveDecoder | None) -> dict[str, int]:
        """What the receiver and the decoder set aside, as the device's counters (deltas)."""
        now = {**rx.counters, **rx.gen2.counters, **(decoder.counters if decoder else {})}
        for k, v in now.items():
            if k not in ("reports", "syncs", "hits", "pairs") and v > seen.get(k, 0):
                self.link.count(k, v - seen.get(k, 0))
        return now
