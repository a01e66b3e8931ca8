"""A usbmon capture of Lighthouse receivers, decoded as live (issue 31 item 3): each USB device's
configuration from its captured control transfers, then its interrupt reports in capture order
through the same `Receiver` the live driver uses.

The devices are the `.usbdevs` file's beside the capture when there is one (libsurvive writes it
with `--usbmon-record`), else every device whose control transfers carry a Lighthouse
configuration (`device_vid` 0x28de: Valve).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from drivers.lighthouse_config import FEATURE, GET_REPORT, ConfigError, ConfigReader
from drivers.lighthouse_receiver import Event, Receiver
from drivers.usbmon import CaptureError, UsbDevice, read_usbdevs, read_usbmon

VALVE_VID = 0x28DE


@dataclass
class CapturedDevice:
    bus: int
    address: int
    codename: str = ""
    vid: int | None = None
    pid: int | None = None
    reader: ConfigReader = field(default_factory=ConfigReader)
    receiver: Receiver = field(default_factory=Receiver)
    problems: list[str] = field(default_factory=list)

    @property
    def serial(self) -> str | None:
        return self.receiver.config.serial if self.receiver.config else None


@dataclass(frozen=True)
class CaptureEvent:
    t_ns: int  # the URB's capture time
    device: CapturedDevice
    event: Event


def usbdevs_beside(capture: str | Path) -> list[UsbDevice] | None:
    p = Path(f"{capture}.usbdevs")
    return read_usbdevs(p) if p.is_file() else None


def decode_capture(
    capture: str | Path, devices: list[UsbDevice] | None = None, errors: list[str] | None = None
) -> Iterator[CaptureEvent]:
    """Every decoded event of the capture in order (module docstring). A capture that cannot be
    read to its end yields what comes before the bad record, then appends the CaptureError's
    message to `errors` (raises it when `errors` is None)."""
    listed = devices if devices is not None else usbdevs_beside(capture)
    known: dict[tuple[int, int], CapturedDevice] = {}
    if listed is not None:
        for d in listed:
            known[(d.bus, d.address)] = CapturedDevice(d.bus, d.address, d.codename, d.vid, d.pid)
    pending: dict[int, bytes] = {}
    try:
        for r in read_usbmon(capture):
            key = (r.bus, r.device)
            dev = known.get(key)
            if dev is None and listed is None:
                dev = known.setdefault(key, CapturedDevice(r.bus, r.device))
            if dev is None:
                continue
            if r.transfer == "control":
                _control(dev, r, pending)
            elif r.transfer == "interrupt" and r.event == "C" and r.inbound and r.status == 0 and r.data:
                for e in dev.receiver.report(r.data):
                    yield CaptureEvent(r.t_ns, dev, e)
    except CaptureError as e:
        if errors is None:
            raise
        errors.append(str(e))


def _control(dev: CapturedDevice, r, pending: dict[int, bytes]) -> None:
    """Feature-report answers feed the device's configuration reader (lighthouse_config); every
    request the host sent reaches the receiver (a radio device's raw mode follows it)."""
    if r.event == "S" and r.setup is not None:
        pending[r.urb_id] = r.setup
        dev.receiver.control_request(r.setup, r.data)
        return
    setup = pending.pop(r.urb_id, None) if r.event == "C" else None
    if setup is None or (setup[0], setup[1]) != GET_REPORT or setup[3] != FEATURE or r.status or not r.data:
        return
    if dev.reader.done:
        return
    try:
        if dev.reader.feed(r.data):
            cfg = dev.reader.device
            if cfg.raw.get("device_vid", VALVE_VID) == VALVE_VID:
                dev.receiver.config = cfg
    except ConfigError as e:
        dev.problems.append(f"record {r.index}: configuration: {e}")
