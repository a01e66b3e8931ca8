"""The simulated world: rooms, network devices, probes and how they move.

Knows geometry and physics, never a driver. Scenario `mscms1` is book §3.2: Cricket beacons on a
3 m ceiling over 6 × 5 m (30 m²), a hand-held probe with listeners A and B on its axis,
d(A−B) = 450 mm, d(A−V) = 540 mm (book §3.2.4.2), moved slowly between poses and held still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def sound_speed_air(T_C: float) -> float:
    """True speed of sound of the simulated (dry) air: c = 331.3·√(1 + T/273.15) m/s."""
    return 331.3 * math.sqrt(1.0 + T_C / 273.15)


@dataclass
class Beacon:
    sensor_id: str
    unique_id: str  # the Cricket's 8-byte id as it prints it: "1:5e:3c:3c:a:0:0:ba"
    position: np.ndarray
    rotation: tuple[float, float, float]
    boresight: np.ndarray  # unit vector the transducer faces


@dataclass
class ProbePose:
    A: np.ndarray
    B: np.ndarray
    V: np.ndarray
    axis: np.ndarray  # unit, from V towards A: the listeners face along it
    moving: bool


@dataclass
class ProbeMotion:
    """Hold a pose `hold_s`, then move at `speed` m/s to the next random pose; repeat.

    Poses: A at `height` ± 0.1 m inside `area`, the axis tilted up to `max_tilt_deg` from vertical
    (an operator holding the probe upright to keep the listeners facing the ceiling)."""

    d_AB: float = 0.450
    d_AV: float = 0.540
    area: tuple[tuple[float, float], tuple[float, float]] = ((1.5, 4.5), (1.25, 3.75))
    height: float = 1.70
    max_tilt_deg: float = 12.0
    speed: float = 0.020
    hold_s: float = 8.0
    step_max: float = 0.6  # the next pose lies within this distance of the current one
    seed: int = 1
    _legs: list = field(default_factory=list, repr=False)

    def _random_pose(self, rng: np.random.Generator, near: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        (x0, x1), (y0, y1) = self.area
        while True:
            A = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), self.height + rng.uniform(-0.1, 0.1)])
            if near is None or np.linalg.norm(A[:2] - near[:2]) <= self.step_max:
                break
        tilt = math.radians(rng.uniform(0, self.max_tilt_deg))
        az = rng.uniform(0, 2 * math.pi)
        axis = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
        return A, axis

    def _build(self, until: float) -> None:
        if not self._legs:
            rng = np.random.default_rng(self.seed)
            A, axis = self._random_pose(rng)
            self._legs.append((0.0, A, axis, A, axis, self.hold_s))  # (t0, A0, ax0, A1, ax1, dur)
            self._rng = rng
        while self._legs[-1][0] + self._legs[-1][5] <= until:
            t0, _, _, A1, ax1, dur = self._legs[-1]
            t = t0 + dur
            if np.allclose(self._legs[-1][1], A1):  # was holding: now move
                A2, ax2 = self._random_pose(self._rng, A1)
                move = max(float(np.linalg.norm(A2 - A1)) / self.speed, 0.1)
                self._legs.append((t, A1, ax1, A2, ax2, move))
            else:  # was moving: now hold
                self._legs.append((t, A1, ax1, A1, ax1, self.hold_s))

    def pose(self, t: float) -> ProbePose:
        """The pose at t, in plain floats: every simulated device asks for it at its own rate (≈ 2,000
        times a second in workshop-full), and 3-vectors cost more in numpy calls than in arithmetic
        (47 → 18 µs)."""
        self._build(t)
        for t0, A0, ax0, A1, ax1, dur in reversed(self._legs):
            if t >= t0:
                f = min(max((t - t0) / dur, 0.0), 1.0)
                a0, a1, x0, x1 = A0.tolist(), A1.tolist(), ax0.tolist(), ax1.tolist()
                A = [p + (q - p) * f for p, q in zip(a0, a1, strict=True)]
                ax = [p + (q - p) * f for p, q in zip(x0, x1, strict=True)]
                n = math.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2])
                ax = [v / n for v in ax]
                moving = a0 != a1  # a hold leg repeats the same array
                return ProbePose(
                    A=np.array(A),
                    B=np.array([a - self.d_AB * x for a, x in zip(A, ax, strict=True)]),
                    V=np.array([a - self.d_AV * x for a, x in zip(A, ax, strict=True)]),
                    axis=np.array(ax),
                    moving=moving,
                )
        raise ValueError("negative time")


def mscms1_beacons(ceiling: float = 3.0) -> list[Beacon]:
    """16 beacons on a 4 × 4 grid (1.5 m × 1.25 m) over the 6 × 5 m ceiling, facing down."""
    beacons = []
    k = 0
    for y in (0.625, 1.875, 3.125, 4.375):
        for x in (0.75, 2.25, 3.75, 5.25):
            k += 1
            uid = f"1:{0x50 + k:x}:3c:{0x10 + 3 * k:x}:a:0:0:{0x80 + 7 * k:x}"
            beacons.append(
                Beacon(f"us-{k:02d}", uid, np.array([x, y, ceiling]), (math.pi, 0.0, 0.0), np.array([0.0, 0.0, -1.0]))
            )
    return beacons
