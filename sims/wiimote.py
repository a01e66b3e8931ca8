"""A simulated Wii Remote IR camera (MScMS-II's camera node, book §3.3.4): HID reports over a TCP
byte stream (one length byte per report), since CI machines have no virtual HID device.

World: the camera's pose and intrinsics, markers moving by a given function. Model: pinhole +
Brown distortion (the site's camera model), 1024×768 integer output (8× of 128×96), at most 4
blobs, sticky slots (a blob keeps its slot while visible, a new one takes the lowest free slot, as
the chip does), a 45°×30° field of view, marker-size visibility (16 mm: 0.05–3.5 m, 40 mm:
0.3–6.0 m, book §3.3.4), centroid noise 0.5 px, ≈100 Hz with its own phase, occasional false
blobs. Answers the IR initialisation with 0x22 acks and streams only once configured; packs its own
report bytes (never imports the driver).
"""

from __future__ import annotations

import math
import select
import socket
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lvmd.sensors.camera import CameraModel
from sims.transport import Listening

RANGE = {0.016: (0.05, 3.5), 0.040: (0.3, 6.0)}


def pack_extended(blobs: list[tuple[int, int, int, int]]) -> bytes:
    """12 bytes, 3 per slot: Xlo, Ylo, [Yhi:2 Xhi:2 size:4]; an empty slot is FF FF FF."""
    out = bytearray(b"\xff" * 12)
    for slot, x, y, size in blobs:
        out[3 * slot : 3 * slot + 3] = bytes(
            [x & 0xFF, y & 0xFF, ((y >> 8) & 3) << 6 | ((x >> 8) & 3) << 4 | (size & 0xF)]
        )
    return bytes(out)


def pack_basic(blobs: list[tuple[int, int, int, int]]) -> bytes:
    """10 bytes, slots (0, 1) and (2, 3) in 5 bytes each."""
    slots = {s: (x, y) for s, x, y, _ in blobs}
    out = bytearray()
    for a, b in ((0, 1), (2, 3)):
        x1, y1 = slots.get(a, (0x3FF, 0x3FF))
        x2, y2 = slots.get(b, (0x3FF, 0x3FF))
        lo1 = (x1 & 0xFF, y1 & 0xFF) if a in slots else (0xFF, 0xFF)
        lo2 = (x2 & 0xFF, y2 & 0xFF) if b in slots else (0xFF, 0xFF)
        hi = ((y1 >> 8) & 3) << 6 | ((x1 >> 8) & 3) << 4 | ((y2 >> 8) & 3) << 2 | ((x2 >> 8) & 3)
        out += bytes([lo1[0], lo1[1], hi, lo2[0], lo2[1]])
    return bytes(out)


def pack_full(blobs: list[tuple[int, int, int, int]]) -> bytes:
    out = bytearray(b"\xff" * 36)
    ext = pack_extended(blobs)
    for slot, x, y, size in blobs:
        out[9 * slot : 9 * slot + 9] = ext[3 * slot : 3 * slot + 3] + bytes(
            [
                max(0, x // 8 - size) & 0x7F,
                max(0, y // 8 - size) & 0x7F,
                min(127, x // 8 + size),
                min(95, y // 8 + size),
                0,
                200,
            ]
        )
    return bytes(out)


@dataclass
class WiimoteCamera:
    position: np.ndarray
    R: np.ndarray  # camera → world
    model: CameraModel
    markers: Callable[[float], np.ndarray]  # t → (n, 3) marker positions
    marker_diameter: float = 0.040
    rate_hz: float = 100.0
    sigma_px: float = 0.5
    false_blob: float = 0.002
    seed: int = 1
    slots: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.phase = self.rng.uniform(0, 1 / self.rate_hz)  # unsynchronised cameras

    def blobs(self, t: float) -> list[tuple[int, int, int, int]]:
        """(slot, x, y, size) of what the chip reports at time t. In plain floats: a camera sees a
        few markers 100 times a second, and numpy calls on 3-vectors cost more than their
        arithmetic (12 cameras spent a fifth of a core here); `_seen_array` is the array form,
        tested equal, noise included (the same draws in the same order)."""
        X = np.atleast_2d(self.markers(t))
        seen = self._seen_scalar(X) if len(X) <= 8 else self._seen_array(X)
        if self.rng.random() < self.false_blob:
            seen[-1] = (int(self.rng.integers(0, 1024)), int(self.rng.integers(0, 768)), 1)
        return self._slotted(seen)

    def _seen_array(self, X: np.ndarray) -> dict[int, tuple[int, int, int]]:
        """marker → (x, y, size) of the markers in view, arrays for any count."""
        loc = (X - self.position) @ self.R
        lo, hi = RANGE.get(self.marker_diameter, (0.3, 6.0))
        seen = {}
        dist = np.linalg.norm(loc, axis=1)
        ahead = np.flatnonzero((loc[:, 2] > 0) & (dist >= lo) & (dist <= hi))
        if len(ahead):  # all markers at once; the noise drawn in the markers' order, as one by one
            uv = self.model.project(loc[ahead]) + self.rng.normal(0, self.sigma_px, (len(ahead), 2))
            sizes = np.clip(np.round(self.marker_diameter * self.model.f[0] / dist[ahead] / 8), 1, 15)
            for marker, (u, v), size, ok in zip(ahead.tolist(), uv, sizes, self.model.in_view(uv), strict=True):
                if ok:
                    seen[marker] = (round(u), round(v), int(size))
        return seen

    def _seen_scalar(self, X: np.ndarray) -> dict[int, tuple[int, int, int]]:
        """`_seen_array` in plain floats."""
        lo, hi = RANGE.get(self.marker_diameter, (0.3, 6.0))
        px, py, pz = self.position.tolist()
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.R.tolist()
        ahead, locs, dists = [], [], []
        for m, (x, y, z) in enumerate(X.tolist()):
            dx, dy, dz = x - px, y - py, z - pz
            lx, ly, lz = dx * r00 + dy * r10 + dz * r20, dx * r01 + dy * r11 + dz * r21, dx * r02 + dy * r12 + dz * r22
            d = math.sqrt(lx * lx + ly * ly + lz * lz)
            if lz > 0 and lo <= d <= hi:
                ahead.append(m)
                locs.append((lx, ly, lz))
                dists.append(d)
        seen: dict[int, tuple[int, int, int]] = {}
        if not ahead:
            return seen
        noise = self.rng.normal(0, self.sigma_px, (len(ahead), 2)).tolist()
        width, height = self.model.size
        f0 = float(self.model.f[0])
        for m, loc, d, (nu, nv) in zip(ahead, locs, dists, noise, strict=True):
            u, v = self.model.project_point(*loc)
            u, v = float(u) + nu, float(v) + nv
            if 0 <= u < width and 0 <= v < height:
                seen[m] = (round(u), round(v), int(min(max(round(self.marker_diameter * f0 / d / 8), 1), 15)))
        return seen

    def _slotted(self, seen: dict[int, tuple[int, int, int]]) -> list[tuple[int, int, int, int]]:
        # sticky slots: keep the slot of a marker still in view, new ones take the lowest free slot
        self.slots = {k: s for k, s in self.slots.items() if k in seen}
        for k in seen:
            if k not in self.slots:
                free = [s for s in range(4) if s not in self.slots.values()]
                if free:
                    self.slots[k] = free[0]
        return sorted((s, *seen[k]) for k, s in self.slots.items())

    def report(self, t: float, mode_report: int) -> list[bytes]:
        b = self.blobs(t)
        buttons, accel = b"\x00\x00", b"\x80\x80\x9a"
        if mode_report == 0x33:
            return [bytes([0x33]) + buttons + accel + pack_extended(b)]
        if mode_report == 0x37:
            return [bytes([0x37]) + buttons + accel + pack_basic(b) + b"\x00" * 6]
        if mode_report == 0x36:
            return [bytes([0x36]) + buttons + pack_basic(b) + b"\x00" * 9]
        full = pack_full(b)
        return [bytes([0x3E]) + buttons + accel[:1] + full[:18], bytes([0x3F]) + buttons + accel[1:2] + full[18:]]


class WiimoteSimulator(Listening):
    """One camera on a TCP report stream; `refuse_acks` simulates a remote whose IR never comes up."""

    def __init__(self, cam: WiimoteCamera, host: str = "127.0.0.1", port: int = 0, refuse_acks: bool = False) -> None:
        self.cam, self.refuse_acks = cam, refuse_acks
        self.host, self.port = host, port
        self.server: socket.socket | None = None
        self.client: socket.socket | None = None
        self.bus = None
        self.stats = {"reports": 0, "acks": 0}
        self._rx = bytearray()
        self._mode: int | None = None

    scheme = "hidstream"

    def unplug(self) -> None:
        for s in (self.client, self.server):
            if s is not None:
                s.close()
        self.client = self.server = None
        self._mode = None

    def _send(self, rep: bytes) -> None:
        if self.client is None:
            return
        try:
            self.client.sendall(bytes([len(rep)]) + rep)
        except OSError:
            self.client, self._mode = None, None

    def _poll(self) -> None:
        if self.server is None:  # unplugged
            return
        if self.client is None:
            try:
                client, _ = self.server.accept()
                client.setblocking(False)
                self.client = client
                self._rx.clear()
                self._mode = None
            except (BlockingIOError, OSError):
                return
        client = self.client
        try:
            while True:
                chunk = client.recv(4096)
                if not chunk:
                    self.client, self._mode = None, None
                    return
                self._rx += chunk
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.client, self._mode = None, None
            return
        while self._rx and len(self._rx) >= 1 + self._rx[0]:
            n = self._rx[0]
            rep = bytes(self._rx[1 : 1 + n])
            del self._rx[: 1 + n]
            if not rep:
                continue
            rid = rep[0]
            if rid in (0x12, 0x13, 0x16, 0x1A) and not self.refuse_acks:
                if rid == 0x12 and len(rep) >= 3:
                    self._mode = rep[2]
                self._send(bytes([0x22, 0, 0, rid, 0]))
                self.stats["acks"] += 1

    def run(self, stop, duration_s: float | None = None, site: str = "cams") -> None:
        import time as _time

        if not self.plugged:
            self.plug()
        t0 = _time.monotonic()
        period = 1.0 / self.cam.rate_hz
        next_t = self.cam.phase
        readable = True
        while not stop.is_set():
            t = _time.monotonic() - t0
            if duration_s is not None and t >= duration_s:
                break
            if readable or self.client is None:  # a read only when the driver sent something
                self._poll()
            if t >= next_t:
                if self.client is not None and self._mode is not None:
                    for rep in self.cam.report(t, self._mode):
                        self._send(rep)
                        self.stats["reports"] += 1
                next_t += period
            readable = self._idle(stop, next_t - (_time.monotonic() - t0))
        self.unplug()

    def _idle(self, stop, until_next_s: float) -> bool:
        """Sleep until the next report is due, waking at once for the driver's commands (select on
        the stream) and at least every 20 ms for a stop or an unplug. (A 2 ms poll per camera cost
        the simulator 6,000 wake-ups a second for 12 cameras; benchmarks/pipeline.py.) True when
        the stream has input (or its state is unknown), so that only then is it read: each system
        call gives up the interpreter lock of a process that runs a dozen cameras."""
        wait = min(max(until_next_s, 0.0), 0.02)
        client = self.client
        if client is None:
            stop.wait(wait)
            return True
        try:
            return bool(select.select([client], [], [], wait)[0])
        except (OSError, ValueError):  # closed meanwhile: the next _poll notices
            stop.wait(wait)
            return True
