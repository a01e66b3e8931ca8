"""Simulated rotary-laser network: transmitters with two tilted fan beams and a strobe, a probe
with two photodiodes on a CAN receiver node, served over socketcand (docs/protocols/rlat-can.md).

The fan hits are found by root-finding on the rotating half-planes themselves (sign change of
n_k(ψ)·s over one turn, refined by Brent's method, back-plane roots rejected), not with the
closed-form model the driver uses, so the two are independent. Each unit has its own speed
(≥ 1 % apart), per-unit tilt offsets and beam lags; timing jitter N(0, σ_t) on every edge;
occlusion drops single pulses; a fan reaches elevations up to ±`fan_extent`.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lvmd.geometry import rotation
from sims.transport import publish_truth
from sims.unplug import UnplugSchedule

TICK_S = 1.0 / 24e6


@dataclass
class SimTransmitter:
    sensor_id: str
    position: np.ndarray
    angles: tuple[float, float, float]  # (ω, φ, κ) of the spin frame
    rev_hz: float
    tilt: tuple[float, float]
    gamma: tuple[float, float]
    phase_s: float = 0.0

    @property
    def R(self) -> np.ndarray:
        return rotation(*self.angles)

    def hit_angles(self, s_local: np.ndarray) -> list[float | None]:
        """Head angle ψ ∈ [0, 2π) at which each fan sweeps over the local direction s (None: no
        hit), in closed form: the fan plane contains s when
            sin λ s_z = cos λ (−sin a s_x + cos a s_y) = cos λ ρ cos(a + δ),   a = ψ − γ,
        ρ = √(s_x² + s_y²), δ = atan2(s_x, s_y); so a = −δ ± acos(tan λ s_z / ρ), of which the
        first in ψ on the emitting half (cos a s_x + sin a s_y > 0) is the hit. (A grid and a
        root finder did this before, at 20 % of the workshop simulator's time.)"""
        sx, sy, sz = (float(v) for v in s_local)
        rho = math.hypot(sx, sy)
        out: list[float | None] = []
        for lam, gam in zip(self.tilt, self.gamma, strict=True):
            hit = None
            c = math.tan(lam) * sz / rho if rho > 0 else 2.0
            if -1.0 <= c <= 1.0:
                delta, spread = math.atan2(sx, sy), math.acos(c)
                for psi in sorted((gam - delta + sign * spread) % (2 * math.pi) for sign in (1.0, -1.0)):
                    a = psi - gam
                    if math.cos(a) * sx + math.sin(a) * sy > 0:  # the emitting half
                        hit = psi
                        break
            out.append(hit)
        return out


@dataclass
class RlatNetwork:
    transmitters: list[SimTransmitter]
    probe_A: np.ndarray
    probe_axis: np.ndarray
    d_AB: float = 0.20
    d_AV: float = 0.30
    sigma_t: float = 30e-9
    occlusion: float = 0.0
    fan_extent: float = math.radians(40.0)
    seed: int = 1
    clock_offset_s: float = 1234.5
    pose: Callable[[float], tuple[np.ndarray, np.ndarray]] | None = (
        None  # t → (A, axis); None: the probe stays at probe_A / probe_axis
    )
    rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def _at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.pose(t) if self.pose is not None else (self.probe_A, self.probe_axis)

    def diodes(self, t: float = 0.0) -> list[np.ndarray]:
        A, axis = self._at(t)
        return [A, A - self.d_AB * axis]

    def truth(self, t: float = 0.0) -> dict[str, np.ndarray]:
        A, axis = self._at(t)
        return {"A": A, "B": A - self.d_AB * axis, "V": A - self.d_AV * axis}

    def events(self, t0: float, t1: float) -> list[tuple[float, int, int]]:
        """(time, diode, kind) of every pulse edge in [t0, t1): strobes and fan hits."""
        out = []
        for tx in self.transmitters:
            Rt = tx.R.T  # rotation() once per transmitter, not per pulse
            T = 1.0 / tx.rev_hz
            n0 = math.ceil((t0 - tx.phase_s) / T)
            t_s = tx.phase_s + n0 * T
            while t_s < t1:
                for d, p in enumerate(self.diodes(t_s)):
                    v = Rt @ (p - tx.position)
                    s = v / np.linalg.norm(v)
                    if math.asin(s[2]) > self.fan_extent or math.asin(s[2]) < -self.fan_extent:
                        continue
                    if self.rng.random() >= self.occlusion:
                        out.append((t_s + self.rng.normal(0, self.sigma_t), d, 0))
                    for psi in tx.hit_angles(s):
                        if psi is not None and self.rng.random() >= self.occlusion:
                            out.append((t_s + psi / (2 * math.pi * tx.rev_hz) + self.rng.normal(0, self.sigma_t), d, 1))
                t_s += T
        out.sort()
        return out


def default_network(seed: int = 1, occlusion: float = 0.0) -> RlatNetwork:
    """Four transmitters around a 10 × 8 m area, a V-bar probe (d_AB 200 mm) near the middle."""
    rng = np.random.default_rng(seed)
    spots = [(0.0, 0.0, 2.2), (10.0, 0.5, 1.6), (9.5, 8.0, 2.4), (0.5, 7.5, 1.4)]
    speeds = (49.2, 50.0, 50.9, 51.7)
    txs = []
    for k, (pos, hz) in enumerate(zip(spots, speeds, strict=True)):
        txs.append(
            SimTransmitter(
                f"tx-{k + 1}",
                np.array(pos),
                (rng.normal(0, 0.01), rng.normal(0, 0.01), rng.uniform(-math.pi, math.pi)),
                hz,
                (math.radians(30 + rng.normal(0, 0.5)), math.radians(-30 + rng.normal(0, 0.5))),
                (0.0, math.radians(90 + rng.normal(0, 1.0))),
                phase_s=rng.uniform(0, 1 / hz),
            )
        )
    axis = np.array([0.1, -0.05, 1.0])
    return RlatNetwork(txs, np.array([4.8, 3.9, 1.3]), axis / np.linalg.norm(axis), seed=seed, occlusion=occlusion)


class RlatSimulator:
    """Real-time pulse events of node `node_id` on a SocketcandServer; truth of A, B, V on the bus."""

    def __init__(
        self, net: RlatNetwork, server, node_id: int = 1, unplug: list[tuple[float, float]] | None = None
    ) -> None:
        self.net, self.server, self.node = net, server, node_id
        self.unplug = UnplugSchedule([("rlat-1", at, dur) for at, dur in unplug or []], {"rlat-1": server})
        self.bus = None
        self.stats = {"events": 0}
        self._seq = 0

    def frame(self, t: float, diode: int, kind: int) -> bytes:
        ticks = round((t + self.net.clock_offset_s) / TICK_S) % (1 << 40)
        width = 480 if kind == 0 else 48  # 20 µs strobe, 2 µs fan
        b0 = (diode & 3) | (kind & 3) << 2 | (self._seq & 0xF) << 4
        self._seq = (self._seq + 1) % 16
        return bytes([b0]) + width.to_bytes(2, "little") + ticks.to_bytes(5, "little")

    def run(self, stop, duration_s: float | None = None, site: str = "rlat") -> None:
        import time as _time

        if not self.server.plugged:
            self.server.plug()
        t0_mono, t0_ns = _time.monotonic(), _time.time_ns()
        t_done, next_truth, next_hb = 0.0, 0.0, 0.0
        pending: list[tuple[float, int, int]] = []
        while not stop.is_set():
            t = _time.monotonic() - t0_mono
            if duration_s is not None and t >= duration_s:
                break
            self.unplug.step(t, self.bus)
            self.server.poll()
            if t + 0.02 > t_done:
                # a chunk holds the revolutions whose strobe falls in it, and their fan pulses come
                # up to a revolution later, after the next chunk's first strobes: merged in time
                # order, as a receiver sends them (appended, they went out up to 20 ms out of order,
                # ≈ 18 "clock jumped" resets a second in the driver's clock model)
                for ev in self.net.events(t_done, t_done + 0.05):
                    heapq.heappush(pending, ev)
                t_done += 0.05
            while pending and pending[0][0] <= t:
                te, d, kind = heapq.heappop(pending)
                self.server.frame(0x300 + self.node, self.frame(te, d, kind), _time.time())
                self.stats["events"] += 1
            if t >= next_hb:
                self.server.frame(0x700 + self.node, bytes([0x05, 2, 75]), _time.time())
                next_hb += 1.0
            if self.bus is not None and t >= next_truth:
                for target, x in self.net.truth(t).items():
                    publish_truth(self.bus, site, target, x, t0_ns + int(t * 1e9))
                next_truth += 0.05
            # events come ≈ 1,000 a second and carry their own tick time: a 2 ms poll sends them in
            # twos and threes (waking for each one, as `idle` would, cost more: docs/performance.md)
            stop.wait(0.002)
        self.server.unplug()


def site_document(net: RlatNetwork, transport: str, endpoint: str, node_id: int = 1) -> dict:
    """The calibrated site of the simulated network (transmitter poses and internal parameters)."""
    return {
        "site": {"name": "rlat", "epoch_window_s": 0.021},
        "zenoh": {"mode": "peer", "listen": [endpoint], "connect": []},
        "diagnostics": {"alpha": 0.01},
        "sensor": [
            {
                "id": tx.sensor_id,
                "system": tx.sensor_id,
                "kind": "angles",
                "position": [float(v) for v in tx.position],
                "rotation": [float(a) for a in tx.angles],
                "sigma": {"theta": 1e-5, "phi": 1e-5},
                "rlat": {"rev_hz": tx.rev_hz, "tilt": list(tx.tilt), "beta": list(tx.gamma)},
            }
            for tx in net.transmitters
        ],
        "device": [
            {
                "id": "rlat-1",
                "driver": "rlat-can",
                "transport": transport,
                "node_id": node_id,
                "targets": ["A", "B"],
                "sigma_t_s": net.sigma_t,
            }
        ],
        "probe": [{"id": "vbar", "targets": ["A", "B"], "tip": "V", "d_AB": net.d_AB, "d_AV": net.d_AV}],
    }
