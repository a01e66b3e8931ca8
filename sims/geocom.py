"""A simulated GeoCOM instrument (a total station / tracker head) measuring a moving reflector.

Error model (book §2.4.2, FARO tracker figures quoted as 2σ): transverse 18 µm + 3 µm/m, ADM
distance 20 µm + 1.1 µm/m; σ is half of each. Injected faults, each with its own probability:
TMC_BUSY (1293), the warning 1284 with valid data, 1285 (angles, no distance), a short reply
`%R1P,0,<id>:0` with no values (ulyxes #18), a late reply (sent after the driver's time-out, so it
arrives while the next request waits, GeoComPy #55), a dropped TCP connection, a corrupted CRC.
Refraction from meteo data is not modelled (the instrument is assumed to correct it).

Bytes: the simulator formats its own replies (and its own CRC, table-driven) and never imports
the driver.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sims.transport import idle, publish_truth
from sims.unplug import UnplugSchedule

_REQ = re.compile(r"^%R1Q,(\d+)(?:,(\d+))?(?:,(\d+))?:(.*)$")


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc_table()


def crc_arc(data: bytes) -> int:
    crc = 0
    for b in data:
        crc = (crc >> 8) ^ _TABLE[(crc ^ b) & 0xFF]
    return crc


@dataclass
class Faults:
    busy: float = 0.0
    warning: float = 0.0
    angle_only: float = 0.0
    short: float = 0.0
    late: float = 0.0
    late_s: float = 1.5
    drop: float = 0.0
    bad_crc: float = 0.0

    @classmethod
    def realistic(cls) -> Faults:
        return cls(busy=0.02, warning=0.02, angle_only=0.01, short=0.005, late=0.005, drop=0.001, bad_crc=0.005)


@dataclass
class GeoComInstrument:
    position: np.ndarray
    rotation: np.ndarray  # R: local → global
    target: Callable[[float], np.ndarray]  # t → reflector position (global)
    seed: int = 1
    faults: Faults = field(default_factory=Faults)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def sigmas(self, r: float) -> tuple[float, float]:
        """(σ_transverse, σ_range) in m at range r (book §2.4.2, 2σ figures halved)."""
        return (18e-6 + 3e-6 * r) / 2, (20e-6 + 1.1e-6 * r) / 2

    def measure(self, t: float) -> tuple[float, float, float, float]:
        """Hz (clockwise), V (zenith), slope distance, angular accuracy, with noise."""
        loc = self.rotation.T @ (self.target(t) - self.position)
        r = float(np.linalg.norm(loc))
        s_t, s_r = self.sigmas(r)
        az = math.atan2(loc[1], loc[0]) + self.rng.normal(0, s_t / r)
        el = math.asin(loc[2] / r) + self.rng.normal(0, s_t / r)
        d = r + self.rng.normal(0, s_r)
        return (-az) % (2 * math.pi), math.pi / 2 - el, d, s_t / r

    def answer(self, request: str, t: float) -> tuple[bytes | None, float, bool]:
        """Reply bytes (None: no reply), its delay in s, and whether to drop the connection."""
        m = _REQ.match(request.strip())
        if not m:
            return None, 0.0, False
        rpc, trid, crc, params = int(m.group(1)), int(m.group(2) or 0), m.group(3), m.group(4)
        f, rnd = self.faults, self.rng.random
        if rnd() < f.drop:
            return None, 0.0, True
        delay = f.late_s if rnd() < f.late else 0.0
        rc, values = 0, []
        if rpc == 0 or rpc == 2008:
            pass
        elif rpc in (2108, 2167, 2082):
            if rnd() < f.busy:
                rc = 1293
            elif rnd() < f.short:
                rc = 0
            else:
                hz, v, sd, acc = self.measure(t)
                if rnd() < f.angle_only:
                    rc, sd = 1285, 0.0
                elif rnd() < f.warning:
                    rc = 1284
                if rpc == 2108:
                    values = [hz, v, sd]
                elif rpc == 2167:
                    values = [hz, v, acc, 0.0, 0.0, 1e-5, sd, t]
                else:
                    X = self.target(t)
                    values = [X[0], X[1], X[2], t, X[0], X[1], X[2], t]
        else:
            rc = 3081  # COM_PROC_UNAVAIL: the RPC does not exist on this instrument
        body = ",".join([str(rc)] + [repr(float(x)) for x in values])
        head = f"%R1P,0,{trid}"
        if crc is not None:
            c = crc_arc((head + ":" + body).encode("ascii"))
            if rnd() < f.bad_crc:
                c ^= 0x5A5A
            head += f",{c}"
        del params
        return (head + ":" + body + "\r\n").encode("ascii"), delay, False


class GeoComSimulator:
    """Serves a GeoComInstrument over a PtyPort or TcpPort in real time, truth on the bus."""

    def __init__(
        self,
        instrument: GeoComInstrument,
        port,
        bus=None,
        target_id: str = "R1",
        unplug: list[tuple[float, float]] | None = None,
        truth_hz: float = 20.0,
    ) -> None:
        self.instrument = instrument
        self.port = port
        self.bus = bus
        self.target_id = target_id
        self.unplug = UnplugSchedule([("geocom", at, dur) for at, dur in unplug or []], {"geocom": port})
        self.truth_period = 1.0 / truth_hz
        self.stats = {"requests": 0, "late": 0, "dropped": 0}

    def run(self, stop, duration_s: float | None = None, site: str = "geocom") -> None:
        import time as _time

        self.port.plug()
        t0, t0_ns = _time.monotonic(), _time.time_ns()
        pending: list[tuple[float, bytes]] = []
        next_truth = 0.0
        while not stop.is_set():
            t = _time.monotonic() - t0
            if duration_s is not None and t >= duration_s:
                break
            self.unplug.step(t, self.bus)
            for cmd in self.port.read_commands():
                self.stats["requests"] += 1
                reply, delay, drop = self.instrument.answer(cmd, t)
                if drop and hasattr(self.port, "drop_client"):
                    self.stats["dropped"] += 1
                    self.port.drop_client()
                    pending.clear()
                    break
                if reply is not None:
                    if delay:
                        self.stats["late"] += 1
                    pending.append((t + delay, reply))
            pending.sort(key=lambda p: p[0])
            while pending and pending[0][0] <= t:
                self.port.write(pending.pop(0)[1])
            if self.bus is not None and t >= next_truth:
                publish_truth(self.bus, site, self.target_id, self.instrument.target(t), t0_ns + int(t * 1e9))
                next_truth += self.truth_period
            due = min(pending[0][0] if pending else math.inf, next_truth if self.bus is not None else math.inf)
            idle(stop, [self.port], due - (_time.monotonic() - t0))  # a request wakes it at once
        self.port.unplug()


def circle_target(center=(4.0, 2.0, 1.0), radius: float = 0.5, period_s: float = 60.0):
    """A reflector moving slowly on a horizontal circle (≈ 50 mm/s for the defaults)."""
    c = np.asarray(center, float)

    def at(t: float) -> np.ndarray:
        a = 2 * math.pi * t / period_s
        return c + radius * np.array([math.cos(a), math.sin(a), 0.0])

    return at


def site_document(
    transport: str,
    endpoint: str,
    position=(0.0, 0.0, 1.5),
    kappa: float = 0.3,
    target: str = "R1",
    options: dict | None = None,
) -> dict:
    """A one-instrument site for `lvmd sim --scenario geocom`."""
    s_ang = 18e-6 / 2 / 5.0  # σ_transverse/R at a typical 5 m; the instrument's own AccAngle is used with full=true
    return {
        "site": {"name": "geocom", "epoch_window_s": 0.002},
        "zenoh": {"mode": "peer", "listen": [endpoint], "connect": []},
        "diagnostics": {"alpha": 0.01},
        "sensor": [
            {
                "id": "ts-1",
                "system": "TS1",
                "kind": "hybrid",
                "position": list(position),
                "rotation": [0.0, 0.0, kappa],
                "sigma": {"d": 10e-6, "d_rel": 0.55e-6, "theta": s_ang, "phi": s_ang},
            }
        ],
        "device": [
            {
                "id": "geocom-1",
                "driver": "geocom",
                "transport": transport,
                "sensor": "ts-1",
                "target": target,
                "rate_hz": 20.0,
                "timeout_s": 0.5,
                "full": True,
                **(options or {}),
            }
        ],
    }
