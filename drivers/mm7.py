"""Bosch MM7.10 IMU on plain CAN (anchors.md §4.8, from bosch-engineering off_highway_mm7p10):
three 8-byte frames, default ids 0x174 TX1 (yaw rate, AY, temperature), 0x178 TX2 (roll rate, AX),
0x17C TX3 (pitch rate, AZ, hardware index).

Signals (little-endian bit positions): rate = raw16@0 × 0.005 − 163.84 °/s; acceleration =
raw16@32 × 0.000127465 − 4.1768 g; 4-bit status at bits 20 and 52; 4-bit message counter at bit 48;
a CRC byte at 56; temperature byte at 24 (°C + 50). A sample is assembled only when TX1–TX3 carry
the same counter; all-zero frames are ignored.
Not verified here: the CRC algorithm (the byte is kept in `raw`, not checked).

Output: a `tilt` observation from gravity while the probe is still: roll = atan2(a_y, a_z),
pitch = atan2(−a_x, √(a_y² + a_z²)), covariance by the law of propagation from σ_a
(`imu.sigma_g`, default 0.002 g); flagged `dynamic` when |a| departs from 1 g by more than 4 σ_a
or a rate exceeds `imu.still_dps` (default 2 °/s).
"""

from __future__ import annotations

import math

import can
import numpy as np

from drivers.base import OPTIONAL_TARGET, SENSOR
from drivers.can_base import CanDriver

TX1, TX2, TX3 = 0x174, 0x178, 0x17C


def bits(data: bytes, start: int, n: int) -> int:
    return (int.from_bytes(data[:8].ljust(8, b"\0"), "little") >> start) & ((1 << n) - 1)


def decode(data: bytes) -> dict:
    """One MM7.10 frame's signals (rate °/s, acceleration g, status, counter, crc, temperature)."""
    if len(data) != 8:
        raise ValueError(f"MM7 frame of {len(data)} bytes, expected 8")
    return {
        "rate": bits(data, 0, 16) * 0.005 - 163.84,
        "acc": bits(data, 32, 16) * 0.000127465 - 4.1768,
        "status1": bits(data, 20, 4),
        "status2": bits(data, 52, 4),
        "counter": bits(data, 48, 4),
        "crc": bits(data, 56, 8),
        "temp_C": bits(data, 24, 8) - 50,
    }


def tilt_from_gravity(a: np.ndarray, sigma_g: float) -> tuple[float, float, np.ndarray]:
    """(roll, pitch) and their covariance from the specific force a = (a_x, a_y, a_z) in g."""
    ax, ay, az = a
    roll = math.atan2(ay, az)
    h = math.hypot(ay, az)
    pitch = math.atan2(-ax, h)
    n2 = ax * ax + h * h
    J = np.array([[0.0, az / (h * h), -ay / (h * h)], [-h / n2, ax * ay / (h * n2), ax * az / (h * n2)]])
    return roll, pitch, J @ J.T * sigma_g**2


class MM7Driver(CanDriver):
    name = "mm7"
    declared_options = (SENSOR, OPTIONAL_TARGET)
    clock_tick_s = 1.0  # t_device: the CAN interface's frame time stamp, s

    def __init__(self, device, site, link) -> None:
        super().__init__(device, site, link)
        o = self.opt
        self.sensor = self.sensor_option()
        p = self.sensor.params.get("imu", {})
        self.sigma_g = float(p.get("sigma_g", 0.002))
        self.still_dps = float(p.get("still_dps", 2.0))
        self.target = o["target"]
        self._frames: dict[int, dict] = {}

    def handle(self, msg: can.Message, t_ns: int) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        if cid not in (TX1, TX2, TX3):
            return
        if not any(data):
            self.link.count("zero_frames")
            return
        self._frames[cid] = decode(data)
        if len(self._frames) < 3:
            return
        counters = {f["counter"] for f in self._frames.values()}
        if len(counters) != 1:
            if cid == TX3:  # a full cycle whose counters disagree: a frame was lost
                self.link.count("counter_mismatch")
                self._frames.clear()
            return
        f1, f2, f3 = self._frames[TX1], self._frames[TX2], self._frames[TX3]
        self._frames.clear()
        a = np.array([f2["acc"], f1["acc"], f3["acc"]])
        roll, pitch, cov = tilt_from_gravity(a, self.sigma_g)
        flags = []
        if (
            abs(np.linalg.norm(a) - 1.0) > 4 * self.sigma_g
            or max(abs(f1["rate"]), abs(f2["rate"]), abs(f3["rate"])) > self.still_dps
        ):
            flags.append("dynamic")
        if any(f["status1"] or f["status2"] for f in (f1, f2, f3)):
            flags.append("status")
        self.publish_tilt(
            msg,
            t_ns,
            roll,
            pitch,
            cov,
            {
                "acc_g": a.tolist(),
                "rates_dps": [f2["rate"], f3["rate"], f1["rate"]],
                "temp_C": f1["temp_C"],
                "counter": f1["counter"],
                "crc": [f1["crc"], f2["crc"], f3["crc"]],
            },
            flags,
        )
