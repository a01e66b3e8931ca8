"""A simulated emScon laser-tracker server on TCP, measuring a moving reflector.

Error model: book §2.4.2 (2σ: angular 18 µm + 3 µm/m, ADM 20 µm + 1.1 µm/m), σ = half; the
reported dStd1..3 are those σ. Meteo: a fixed air state reported with every result (refraction is
taken as corrected by the tracker). Faults: ServerBusy errors, error packets for unknown commands,
truncated packets, garbage bytes, dropped connections, unsolicited SystemStatusChange packets.
Packs its own bytes (little-endian C structs as in docs/protocols/emscon.md); never imports the
driver.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sims.transport import publish_truth

HDR = "<iI"
RESULT = "<iIII"
SINGLE = "<iIIIi3d3dd3d3dd3d"


@dataclass
class TrackerFaults:
    busy: float = 0.0
    truncated: float = 0.0
    garbage: float = 0.0
    drop: float = 0.0
    unsolicited: float = 0.0

    @classmethod
    def realistic(cls) -> TrackerFaults:
        return cls(busy=0.02, truncated=0.005, garbage=0.005, drop=0.001, unsolicited=0.01)


@dataclass
class Tracker:
    position: np.ndarray
    rotation: np.ndarray
    target: Callable[[float], np.ndarray]
    seed: int = 1
    faults: TrackerFaults = field(default_factory=TrackerFaults)
    meteo: tuple[float, float, float] = (20.5, 1013.25, 45.0)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.initialised = False
        self.cs = None

    def result(self, cmd: int, status: int) -> bytes:
        return struct.pack(RESULT, struct.calcsize(RESULT), 0, cmd, status)

    def error(self, cmd: int, status: int) -> bytes:
        return struct.pack(RESULT, struct.calcsize(RESULT), 1, cmd, status)

    def measurement(self, t: float) -> bytes:
        loc = self.rotation.T @ (self.target(t) - self.position)
        r = float(np.linalg.norm(loc))
        s_t, s_r = (18e-6 + 3e-6 * r) / 2, (20e-6 + 1.1e-6 * r) / 2
        az = math.atan2(loc[1], loc[0]) + self.rng.normal(0, s_t / r)
        zen = math.acos(loc[2] / r) + self.rng.normal(0, s_t / r)
        d = r + self.rng.normal(0, s_r)
        std = (s_t / r, s_t / r, s_r)
        return struct.pack(
            SINGLE,
            struct.calcsize(SINGLE),
            2,
            0,
            0,
            0,
            az,
            zen,
            d,
            *std,
            math.sqrt(sum(s * s for s in std)),
            0.0,
            0.0,
            0.0,
            *std,
            math.sqrt(sum(s * s for s in std)),
            *self.meteo,
        )

    def answer(self, packet: bytes, t: float) -> tuple[list[bytes], bool]:
        """Packets to send for one client packet, and whether to drop the connection."""
        f, rnd = self.faults, self.rng.random
        if rnd() < f.drop:
            return [], True
        out: list[bytes] = []
        if rnd() < f.unsolicited:
            out.append(struct.pack("<iII", 12, 8, int(self.rng.integers(1, 20))))
        if rnd() < f.garbage:
            out.append(bytes(self.rng.integers(0, 256, int(self.rng.integers(1, 40)), dtype=np.uint8)))
        _size, _typ, cmd = struct.unpack_from("<iII", packet)
        if cmd == 7:  # Initialize
            self.initialised = True
            out.append(self.result(cmd, 0))
        elif cmd == 5:  # SetUnits: only SI (all zero) is accepted here
            units = struct.unpack_from("<5I", packet, 12)
            out.append(self.result(cmd, 0 if not any(units) else 3))
        elif cmd == 10:  # SetCoordinateSystemType
            self.cs = struct.unpack_from("<I", packet, 12)[0]
            out.append(self.result(cmd, 0 if self.cs == 7 else 2))
        elif cmd == 1:  # GetSystemStatus
            out.append(struct.pack("<iIII4Ii", 36, 0, cmd, 0, 0, 0, 0, 0, 123456))
        elif cmd == 49:  # StartMeasurement
            if not self.initialised:
                out.append(self.error(cmd, 39))  # TrackerNotInitialized
            elif rnd() < f.busy:
                out.append(self.error(cmd, 1))  # ServerBusy
            else:
                out.append(self.result(cmd, 0))
                m = self.measurement(t)
                if rnd() < f.truncated:
                    m = m[: int(self.rng.integers(8, len(m)))]
                out.append(m)
        else:
            out.append(self.error(cmd, 2))  # NotImplemented
        return out, False


class EmsconSimulator:
    """Serves a Tracker on a TcpPort in real time; truth of the reflector on the bus."""

    def __init__(self, tracker: Tracker, port, bus=None, target_id: str = "R1", truth_hz: float = 20.0) -> None:
        self.tracker, self.port, self.bus, self.target_id = tracker, port, bus, target_id
        self.truth_period = 1.0 / truth_hz
        self.stats = {"packets": 0, "dropped": 0}
        self._rx = bytearray()

    def run(self, stop, duration_s: float | None = None, site: str = "tracker") -> None:
        import time as _time

        if not self.port.plugged:
            self.port.plug()
        t0, t0_ns = _time.monotonic(), _time.time_ns()
        next_truth = 0.0
        while not stop.is_set():
            t = _time.monotonic() - t0
            if duration_s is not None and t >= duration_s:
                break
            had_client = self.port.client is not None
            self._rx += self.port.read_bytes()
            if had_client and self.port.client is None:
                self._rx.clear()
            while len(self._rx) >= 8:
                size = struct.unpack_from("<i", self._rx)[0]
                if size < 12 or size > 4096:
                    self._rx.clear()
                    break
                if len(self._rx) < size:
                    break
                pkt = bytes(self._rx[:size])
                del self._rx[:size]
                self.stats["packets"] += 1
                replies, drop = self.tracker.answer(pkt, t)
                if drop:
                    self.stats["dropped"] += 1
                    self.port.drop_client()
                    self._rx.clear()
                    break
                for r in replies:
                    self.port.write(r)
            if self.bus is not None and t >= next_truth:
                publish_truth(self.bus, site, self.target_id, self.tracker.target(t), t0_ns + int(t * 1e9))
                next_truth += self.truth_period
            # answer as soon as asked: with a 1 ms poll a 1 kHz StartMeasurement cycle got ≈ 530 answers
            # a second; the truth still goes out on time
            self.port.wait_readable(min(0.005, max(0.0, next_truth - t)) if self.bus is not None else 0.005)
        self.port.unplug()
