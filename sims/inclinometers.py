"""Simulated probe inclinometers on a CAN bus served by socketcand: a CANopen CiA 410 node and a
Bosch MM7.10 IMU, both on a probe whose roll and pitch change slowly.

CiA 410 node: boots pre-operational, heartbeat every 1 s, sends TPDO1 (slope long16, lateral16,
0.01°) at `rate_hz` only once an NMT start for its node id arrives; EMCY frames on request.
MM7.10: TX1/TX2/TX3 at `rate_hz` with a shared 4-bit counter; accelerations are gravity in the
sensor frame plus N(0, σ_g). Packs its own frames; never imports the drivers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from sims.transport import idle
from sims.unplug import UnplugSchedule


class TiltSource(Protocol):
    """Anything that says the probe's (roll, pitch) in rad at t (s): a TiltMotion, a probe's pose."""

    def at(self, t: float) -> tuple[float, float]: ...


@dataclass
class TiltMotion:
    amp_rad: tuple[float, float] = (0.05, 0.03)
    period_s: tuple[float, float] = (40.0, 55.0)

    def at(self, t: float) -> tuple[float, float]:
        """(roll, pitch) in rad."""
        return (
            self.amp_rad[0] * math.sin(2 * math.pi * t / self.period_s[0]),
            self.amp_rad[1] * math.sin(2 * math.pi * t / self.period_s[1]),
        )


@dataclass
class CiA410Node:
    node: int = 0x10
    resolution_deg: float = 0.01
    sigma_rad: float = math.radians(0.01)
    rate_hz: float = 100.0
    seed: int = 1
    state: int = 0x7F
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._next_hb = 0.0
        self._next_pdo = 0.0

    def frames(self, t: float, roll: float, pitch: float, nmt: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        for cid, data in nmt:
            if cid == 0x000 and len(data) >= 2 and data[0] == 0x01 and data[1] in (0, self.node):
                self.state = 0x05
        out = []
        if t >= self._next_hb:
            out.append((0x700 + self.node, bytes([self.state])))
            self._next_hb += 1.0
        if self.state == 0x05 and t >= self._next_pdo:
            k = math.radians(self.resolution_deg)
            lon = round((pitch + self._rng.normal(0, self.sigma_rad)) / k)
            lat = round((roll + self._rng.normal(0, self.sigma_rad)) / k)
            out.append(
                (0x180 + self.node, lon.to_bytes(2, "little", signed=True) + lat.to_bytes(2, "little", signed=True))
            )
            self._next_pdo += 1.0 / self.rate_hz
        return out

    def next_due(self) -> float:
        """When `frames` next has a frame to give (s of the run): a heartbeat, or a PDO once operational."""
        return min(self._next_hb, self._next_pdo if self.state == 0x05 else math.inf)

    def emcy(self, code: int = 0x5000, register: int = 0x01) -> tuple[int, bytes]:
        return 0x080 + self.node, code.to_bytes(2, "little") + bytes([register, 0, 0, 0, 0, 0])


@dataclass
class MM7Node:
    sigma_g: float = 0.002
    rate_hz: float = 100.0
    seed: int = 2

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._next = 0.0
        self._counter = 0

    @staticmethod
    def _pack(rate_dps: float, acc_g: float, counter: int, temp_C: int = 25) -> bytes:
        r = round((rate_dps + 163.84) / 0.005) & 0xFFFF
        a = round((acc_g + 4.1768) / 0.000127465) & 0xFFFF
        v = r | ((temp_C + 50) & 0xFF) << 24 | a << 32 | (counter & 0xF) << 48
        return v.to_bytes(8, "little")

    def next_due(self) -> float:
        """When `frames` next has frames to give (s of the run)."""
        return self._next

    def frames(self, t: float, roll: float, pitch: float) -> list[tuple[int, bytes]]:
        if t < self._next:
            return []
        self._next += 1.0 / self.rate_hz
        g = np.array([-math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch)])
        a = g + self._rng.normal(0, self.sigma_g, 3)
        c = self._counter
        self._counter = (c + 1) % 16
        return [(0x174, self._pack(0.0, a[1], c)), (0x178, self._pack(0.0, a[0], c)), (0x17C, self._pack(0.0, a[2], c))]


class TiltSimulator:
    """Both nodes on one socketcand bus; `unplug` = [(at_s, for_s)] stops the server for a while."""

    def __init__(
        self,
        server,
        motion: TiltSource | None = None,
        cia: CiA410Node | None = None,
        mm7: MM7Node | None = None,
        unplug: list[tuple[float, float]] | None = None,
    ) -> None:
        self.server = server
        self.motion = motion or TiltMotion()
        self.cia, self.mm7 = cia or CiA410Node(), mm7 or MM7Node()
        # a power cycle: the CiA 410 node boots again, pre-operational
        self.unplug = UnplugSchedule(
            [("can", at, dur) for at, dur in unplug or []], {"can": server}, on_unplug=self._power_cycled
        )
        self.bus = None
        self.stats = {"frames": 0}

    def _power_cycled(self, device: str) -> None:
        self.cia.state = 0x7F

    def run(self, stop, duration_s: float | None = None, site: str = "tilt") -> None:
        import time as _time

        if not self.server.plugged:
            self.server.plug()
        t0 = _time.monotonic()
        while not stop.is_set():
            t = _time.monotonic() - t0
            if duration_s is not None and t >= duration_s:
                break
            self.unplug.step(t, self.bus)
            self.server.poll()
            nmt, self.server.received = self.server.received, []
            roll, pitch = self.motion.at(t)
            for cid, data in self.cia.frames(t, roll, pitch, nmt) + self.mm7.frames(t, roll, pitch):
                self.server.frame(cid, data, _time.time())
                self.stats["frames"] += 1
            due = min(self.cia.next_due(), self.mm7.next_due())
            idle(stop, [self.server], due - (_time.monotonic() - t0))  # an NMT command wakes it at once
        self.server.unplug()
