"""Wii Remote IR camera over HID (anchors.md §4.2; wiibrew, cwiid, wiiuse).

Transport: hidapi (`hid://057e:0306`, `hid://057e:0330`, optionally `hid://057e:0306/<serial>`);
where no HID device can exist (CI) the same reports travel over a TCP byte stream
(`hidstream://host:port`, each report prefixed by one length byte). Output reports are written as
[report id, payload…]; input reports arrive as [report id, payload…].

Initialisation (wiibrew, cwiid state.c, wiiuse ir.c), every register write acknowledged by a 0x22
report and retried: 0x13 ← 0x04; 0x1A ← 0x04; write 0x08 to 0xB00030; sensitivity block 1 (9
bytes) to 0xB00000; block 2 (2 bytes) to 0xB0001A; the mode (1 basic, 3 extended, 5 full) to
0xB00033; 0x08 to 0xB00030 again; then the reporting mode with 0x12 (continuous): 0x36/0x37 basic,
0x33 extended, 0x3E+0x3F full. Input reports 0x33 (buttons, accel, 12 IR bytes), 0x36 (buttons,
10 IR, 9 ext), 0x37 (buttons, accel, 10 IR, 6 ext), 0x3E/0x3F (interleaved halves of 36 IR bytes).

Blobs become `angles` observations through the site's `camera` model (lvmd/sensors/camera.py) with
σ_px (book §8.8.1: 0.5 px) plus the integer rounding (1/12 px²); `target` is the device's `target`
when it names the only marker this camera looks at, else null (matched by epipolar geometry in
fusion). When the camera cannot be used the driver says why: `not_found` (no such HID device),
`ack_failed` (no or bad 0x22 ack), `no_ir_reports` (initialised, but no IR report within 2 s).
"""

from __future__ import annotations

import threading
import time
from urllib.parse import urlparse

import numpy as np

from drivers.base import OPTIONAL_TARGET, SENSOR, Driver
from drivers.options import Option, one_of
from drivers.pixart import decode_basic, decode_extended, decode_full
from drivers.tcp_port import TcpPort
from lvmd.model import UNSTAMPED, Observation
from lvmd.sensors.camera import CameraModel

MODES = {"basic": (1, 0x37), "extended": (3, 0x33), "full": (5, 0x3E)}
SENSITIVITY = (bytes.fromhex("000000000000900041"), bytes.fromhex("4000"))  # cwiid "max sensitivity"
IR_REPORTS = {0x33, 0x36, 0x37, 0x3E, 0x3F}


class HidUnavailable(OSError):
    pass


class HidapiTransport:
    """A real Wii Remote through hidapi."""

    def __init__(self, vid: int, pid: int, serial: str | None = None) -> None:
        try:
            import hid
        except ImportError as e:  # pragma: no cover - hidapi is a dependency
            raise HidUnavailable(f"hidapi not importable: {e}") from None
        self.dev = hid.device()
        try:
            self.dev.open(vid, pid, serial)
        except OSError as e:
            seen = [f"{d['vendor_id']:04x}:{d['product_id']:04x}" for d in hid.enumerate()]
            raise HidUnavailable(f"no HID device {vid:04x}:{pid:04x} ({e}); devices seen: {seen or 'none'}") from None
        self.dev.set_nonblocking(False)

    def write(self, report: bytes) -> None:
        self.dev.write(list(report))

    def read(self, timeout_s: float) -> bytes | None:
        data = self.dev.read(64, int(timeout_s * 1000))
        return bytes(data) if data else None

    def close(self) -> None:
        self.dev.close()


class StreamTransport:
    """HID reports over a TCP stream, one length byte before each report (simulators, CI). The
    stream is a `TcpPort`: one recv() per read, bounded by the time left (docs/performance.md,
    "a tenth session")."""

    def __init__(self, host: str, port: int) -> None:
        try:
            self.port = TcpPort(host, port, connect_timeout_s=1.0)
        except OSError as e:
            raise HidUnavailable(f"no HID report stream at {host}:{port}: {e}") from None
        self._buf = bytearray()

    def write(self, report: bytes) -> None:
        self.port.write(bytes([len(report)]) + report)

    def read(self, timeout_s: float) -> bytes | None:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._buf and len(self._buf) >= 1 + self._buf[0]:
                n = self._buf[0]
                rep = bytes(self._buf[1 : 1 + n])
                del self._buf[: 1 + n]
                if n:
                    return rep
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.port.timeout = left
            self._buf += self.port.read_available(4096)  # b"" on time-out; a closed stream raises OSError
            if len(self._buf) > 1 << 16:
                raise OSError("report stream overflow")

    def close(self) -> None:
        self.port.close()


def open_hid(url: str):
    u = urlparse(url)
    if u.scheme == "hid":
        vid, _, pid = u.netloc.partition(":")
        return HidapiTransport(int(vid, 16), int(pid, 16), u.path.strip("/") or None)
    if u.scheme == "hidstream":
        return StreamTransport(u.hostname or "127.0.0.1", u.port or 0)
    raise ValueError(f"HID transport {url!r}: expected hid://vid:pid or hidstream://host:port")


def write_register(address: int, data: bytes) -> bytes:
    """Output report 0x16: flags 0x04 (registers), 3-byte address, size, 16 data bytes."""
    if len(data) > 16:
        raise ValueError("at most 16 bytes per register write")
    return bytes([0x16, 0x04]) + address.to_bytes(3, "big") + bytes([len(data)]) + data.ljust(16, b"\0")


def ir_blobs(report: bytes, half: dict) -> list | None:
    """Blobs of an IR input report (None for other reports, and for an empty read); `half` holds a
    full-mode 0x3E half."""
    if not report:
        return None
    rid = report[0]
    if rid == 0x33 and len(report) >= 18:
        return decode_extended(report[6:18])
    if rid == 0x36 and len(report) >= 13:
        return decode_basic(report[3:13])
    if rid == 0x37 and len(report) >= 16:
        return decode_basic(report[6:16])
    if rid in (0x3E, 0x3F) and len(report) >= 22:
        half[rid] = report[4:22]
        if rid == 0x3F and 0x3E in half:
            data = half.pop(0x3E) + half.pop(0x3F)
            return decode_full(data)
        return []
    if rid in IR_REPORTS:
        raise ValueError(f"IR report 0x{rid:02x} of {len(report)} bytes is too short")
    return None


class WiimoteDriver(Driver):
    name = "wiimote"
    declared_options = (
        SENSOR,
        Option("ir_mode", str, "extended", "IR camera report mode", one_of(*MODES)),
        OPTIONAL_TARGET,
    )
    open_failed_event = "not_found"
    ACK_TIMEOUT_S = 0.5
    IR_TIMEOUT_S = 2.0

    def __init__(self, device, site, link) -> None:
        super().__init__(device, site, link)
        o = self.opt
        self.sensor = self.sensor_option()
        if "camera" not in self.sensor.params:
            raise ValueError(f"sensor {self.sensor.id!r}: a camera needs a `camera = {{…}}` table")
        self.camera = CameraModel.from_params(self.sensor.params["camera"])
        # the chip reports integer pixels: the centroid noise plus the rounding's 1/12 px² (made once,
        # not per report: np.eye is ≈ 3 µs of a 20 µs report, benchmarks/coldpath.py)
        self._cov_px = np.eye(2) * (self.camera.sigma_px**2 + 1.0 / 12.0)
        self.mode = o["ir_mode"]
        self.target = o["target"]

    def _write_acked(self, t, report: bytes, what: str, tries: int = 3) -> bool:
        for attempt in range(tries):
            t.write(report)
            deadline = self.io.monotonic() + self.ACK_TIMEOUT_S
            while self.io.monotonic() < deadline:
                r = t.read(deadline - self.io.monotonic())
                if r and r[0] == 0x22 and len(r) >= 5 and r[3] == report[0]:
                    if r[4] == 0:
                        return True
                    self.link.diag("ack_failed", device=self.device.id, step=what, error_code=r[4], attempt=attempt + 1)
                    break
            self.link.count("ack_retries")
        self.link.diag("ack_failed", device=self.device.id, step=what, error="no acknowledgement after retries")
        return False

    def initialise(self, t) -> bool:
        mode, report = MODES[self.mode]
        steps = [
            (bytes([0x13, 0x04]), "IR enable"),
            (bytes([0x1A, 0x04]), "IR enable 2"),
            (write_register(0xB00030, b"\x08"), "control"),
            (write_register(0xB00000, SENSITIVITY[0]), "sensitivity 1"),
            (write_register(0xB0001A, SENSITIVITY[1]), "sensitivity 2"),
            (write_register(0xB00033, bytes([mode])), "mode"),
            (write_register(0xB00030, b"\x08"), "control"),
            (bytes([0x12, 0x04, report]), "reporting mode"),
        ]
        return all(self._write_acked(t, rep, what) for rep, what in steps)

    def observations(self, blobs, t_ns: int) -> list[Observation]:
        if not blobs:
            return []
        uv = np.array([[b.x, b.y] for b in blobs], float)
        ang, cov = self.camera.pixels_to_angles(uv, self._cov_px)
        target = self.target if len(blobs) == 1 else None
        out = []
        for b, a, c in zip(blobs, ang.tolist(), cov, strict=True):
            out.append(
                Observation(
                    self.site.name,
                    self.sensor.id,
                    target,
                    t_ns,
                    UNSTAMPED,
                    "angles",
                    {"theta": a[0], "phi": a[1]},
                    c,
                    {"u": b.x, "v": b.y, "size": b.size, "slot": b.slot, "device": self.device.id},
                    t_host_ns=t_ns,
                )
            )
        return out

    def open(self):
        return self.io.open("hid", open_hid, self.device.transport)

    def session(self, t, stop: threading.Event) -> str:
        if not self.initialise(t):
            return "IR initialisation not acknowledged"
        half: dict = {}
        up = False
        last_ir = self.io.monotonic()
        while not stop.is_set():
            r = t.read(0.1)
            now = self.io.monotonic()
            if r is None:
                if now - last_ir > self.IR_TIMEOUT_S:
                    self.link.diag(
                        "no_ir_reports",
                        device=self.device.id,
                        error=f"initialised, but no IR report for {self.IR_TIMEOUT_S} s",
                    )
                    return "no IR reports"
                continue
            try:
                blobs = ir_blobs(r, half)
            except ValueError as e:
                self.link.count("bad_reports")
                self.link.diag("bad_report", device=self.device.id, error=str(e))
                continue
            if blobs is None:
                continue
            last_ir = now
            if not up:
                self.link.connected(True)
                up = True
            self.link.count("ir_reports")
            for o in self.observations(blobs, self.io.now_ns()):
                self.link.observation(o)
        return "stopped"
