"""CANopen CiA 410 inclinometer (anchors.md §4.8): slopes in a TPDO, heartbeat, EMCY.

Objects: 0x6000 resolution (default 0.01°), 0x6010 slope long16, 0x6020 slope lateral16; the
default TPDO1 (COB-ID 0x180 + node id) carries slope long16 (int16, bytes 0–1) and slope lateral16
(int16, bytes 2–3), little-endian as CANopen is. Heartbeat COB-ID 0x700 + node: one byte NMT state
(0x00 boot-up, 0x04 stopped, 0x05 operational, 0x7F pre-operational); the driver answers a
pre-operational node with NMT "start remote node" (COB-ID 0x000, data [0x01, node]). EMCY COB-ID
0x080 + node: error code (u16), error register (u8) → a diag event.

Output: a `tilt` observation of the sensor (roll = lateral slope, pitch = longitudinal slope, rad;
the mapping of axes to the probe frame is the site's), σ² = `inclinometer.sigma_rad`² plus the
quantisation resolution²/12.
Assumption: the 16-bit TPDO mapping (device class C1/C2); 32-bit objects are not decoded.
"""

from __future__ import annotations

import math
import struct

import can
import numpy as np

from drivers.base import OPTIONAL_TARGET, SENSOR
from drivers.can_base import CanDriver
from drivers.options import Option, in_range

NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}


def decode_tpdo1(data: bytes, resolution_deg: float) -> tuple[float, float]:
    """(longitudinal, lateral) slope in rad from TPDO1's two int16."""
    if len(data) < 4:
        raise ValueError(f"TPDO1 of {len(data)} bytes, expected ≥ 4")
    lon, lat = struct.unpack_from("<hh", data)
    k = math.radians(resolution_deg)
    return lon * k, lat * k


class CiA410Driver(CanDriver):
    name = "cia410"
    declared_options = (
        Option("node_id", int, 0x10, "CANopen node id of the inclinometer", in_range(1, 127)),
        SENSOR,
        OPTIONAL_TARGET,
    )
    clock_tick_s = 1.0  # t_device: the CAN interface's frame time stamp, s

    def __init__(self, device, site, link) -> None:
        super().__init__(device, site, link)
        o = self.opt
        self.node = o["node_id"]
        self.sensor = self.sensor_option()
        p = self.sensor.params.get("inclinometer", {})
        self.resolution = float(p.get("resolution_deg", 0.01))
        # the sensor's noise plus the quantisation of a 16-bit slope (resolution²/12)
        self.sigma = math.sqrt(
            float(p.get("sigma_rad", math.radians(0.01))) ** 2 + math.radians(self.resolution) ** 2 / 12.0
        )
        self.target = o["target"]
        self.state: int | None = None
        self.bus = None

    def on_open(self, bus) -> None:
        self.bus = bus

    def handle(self, msg: can.Message, t_ns: int) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        if cid == 0x180 + self.node:
            lon, lat = decode_tpdo1(data, self.resolution)
            self.publish_tilt(
                msg,
                t_ns,
                lat,
                lon,
                np.eye(2) * self.sigma**2,
                {
                    "slope_long16": struct.unpack_from("<h", data)[0],
                    "slope_lat16": struct.unpack_from("<h", data, 2)[0],
                    "resolution_deg": self.resolution,
                    "node_id": self.node,
                },
            )
        elif cid == 0x700 + self.node:
            if len(data) < 1:
                raise ValueError("empty heartbeat")
            state = data[0] & 0x7F
            if state != self.state:
                self.link.diag(
                    "nmt_state", device=self.device.id, node=self.node, state=NMT_STATES.get(state, f"0x{state:02x}")
                )
                self.state = state
            if state in (0x00, 0x7F) and self.bus is not None:
                self.bus.send(can.Message(arbitration_id=0x000, data=[0x01, self.node], is_extended_id=False))
        elif cid == 0x080 + self.node:
            if len(data) < 3:
                raise ValueError("short EMCY")
            code, reg = struct.unpack_from("<HB", data)
            self.link.count("emcy")
            self.link.diag(
                "emcy", device=self.device.id, node=self.node, error_code=f"0x{code:04x}", error_register=reg
            )
