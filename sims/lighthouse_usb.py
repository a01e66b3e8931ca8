"""A Vive Tracker (2018, 28de:2300) seeing Lighthouse 2 base stations, served over USB/IP
(issue 31 item 6): the `lighthouse-usb` driver opens it with pyusb through drivers/usbip.py as it
opens a real tracker through libusb.

The device, as libsurvive's driver and the shared captures show one:
- descriptors: three HID interfaces, interrupt IN endpoints 0x81 (IMU), 0x83 (light), 0x84
  (buttons);
- its configuration: zlib JSON served by GET_REPORT feature 0x10 (`10 hh ll`: the stream's length,
  big-endian) and 0x11 (`11 n <n bytes>`, until n = 0);
- SET_REPORT feature 0x04 sets the light mode: until `04 01 …` (raw mode 1) it sends Lighthouse 2
  light as report 0x27 (a format lvmd does not decode: the driver's cue to switch, as libsurvive
  switches); then report 0x28: a length byte, then channel bytes (`cccc0001`) and little-endian
  u32 items: a sync (bit 1 clear: bits 2-25 the 24-bit 48 MHz time, bit 26 the OOTX bit) or a hit
  (bit 1 set: bit 2 half a tick, bits 3-26 the time, bits 27-31 the photodiode's number, which the
  configuration's channelMap maps to its modelPoints index; here a permutation, so the driver must
  apply it);
- report 0x20 every 4 ms: the three newest IMU samples (i16 accel[3], i16 gyro[3], u32 timecode,
  u8 sequence), accel counts = (f/scale + bias/1000)·8192/2 of the specific force f in g.

Its 32-bit 48 MHz counter starts 5 s before it wraps, so every run crosses a wrap; it runs at the
stations' rate (no clock error: the deck's simulator has one). Each station's calibration reaches
the driver as OOTX bits, one per revolution (sims/lighthouse_deck.py's encoder).
"""

from __future__ import annotations

import json
import math
import struct
import time
import zlib
from collections.abc import Sequence

import numpy as np

from lvmd.geometry import angles_of, rotation
from lvmd.sensors.lighthouse_timing import CHANNEL_HZ
from lvmd.sensors.rlat import LH2_LAG, lh2_plane_angles
from sims.lighthouse_deck import CALS, FOV_RAD, SimStation, _looking_at, revolutions_until
from sims.transport import publish_truth
from sims.unplug import UnplugSchedule
from sims.usbip_server import STALL, Gadget, UsbipServer

VID, PID = 0x28DE, 0x2300
EP_IMU, EP_LIGHT, EP_BUTTONS = 0x81, 0x83, 0x84
TICK_HZ = 48e6
IMU_PERIOD_S = 0.004
ACC_SCALE = (1.002, 0.998, 1.001)
ACC_BIAS = (12.0, -8.0, 20.0)  # thousandths of a g, as the configurations give it


def tracker_layout() -> tuple[np.ndarray, np.ndarray]:
    """Photodiodes of a puck 90 mm across (device frame, m): a ring of 12 on the rim facing out
    and 30° up, a ring of 8 on the dome facing 60° up, 2 on the top."""
    pts, nrm = [], []
    for k in range(12):
        a = 2 * math.pi * k / 12
        pts.append([0.045 * math.cos(a), 0.045 * math.sin(a), 0.0])
        nrm.append([math.cos(a) * math.cos(math.radians(30)), math.sin(a) * math.cos(math.radians(30)), 0.5])
    for k in range(8):
        a = 2 * math.pi * (k + 0.5) / 8
        pts.append([0.03 * math.cos(a), 0.03 * math.sin(a), 0.016])
        nrm.append([0.5 * math.cos(a), 0.5 * math.sin(a), math.sin(math.radians(60))])
    pts += [[0.008, 0.0, 0.022], [-0.008, 0.0, 0.022]]
    nrm += [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]
    n = np.array(nrm)
    return np.array(pts), n / np.linalg.norm(n, axis=1)[:, None]


def tracker_config(serial: str) -> dict:
    pts, nrm = tracker_layout()
    cmap = [(7 * i + 3) % 32 for i in range(len(pts))]  # the number each photodiode reports (< 32)
    return {
        "device_class": "generic_tracker", "device_serial_number": serial, "device_vid": VID, "device_pid": PID,
        "lighthouse_config": {"modelPoints": pts.tolist(), "modelNormals": nrm.tolist(), "channelMap": cmap},
        "imu": {"acc_bias": list(ACC_BIAS), "acc_scale": list(ACC_SCALE), "gyro_bias": [0.0] * 3,
                "gyro_scale": [1.0] * 3, "plus_x": [0.0, 1.0, 0.0], "plus_z": [0.0, 0.0, 1.0],
                "position": [0.0, 0.0, 0.01]},
    }  # fmt: skip


def _descriptors() -> tuple[bytes, bytes]:
    device = struct.pack("<BBHBBBBHHHBBBB", 18, 1, 0x0200, 0, 0, 0, 64, VID, PID, 0x0100, 1, 2, 3, 1)
    body = b""
    for n, ep in enumerate((EP_IMU, EP_LIGHT, EP_BUTTONS)):
        body += struct.pack("<BBBBBBBBB", 9, 4, n, 0, 1, 3, 0, 0, 0)  # a HID interface, one endpoint
        body += struct.pack("<BBHBBBH", 9, 0x21, 0x0111, 0, 1, 0x22, 64)  # its HID descriptor
        body += struct.pack("<BBBBHB", 7, 5, ep, 3, 64, 1)  # interrupt IN, 64 bytes, every 1 ms
    config = struct.pack("<BBHBBBBB", 9, 2, 9 + len(body), 3, 1, 0, 0x80, 250) + body
    return device, config


class TrackerGadget(Gadget):
    """The tracker's USB face (module docstring)."""

    def __init__(self, busid: str, busnum: int, devnum: int, config: dict) -> None:
        device, configuration = _descriptors()
        super().__init__(busid, busnum, devnum, device, configuration, [(3, 0, 0)] * 3)
        self.stream = zlib.compress(json.dumps(config).encode())
        self.offset = 0
        self.raw_mode = False
        self.requests: list[bytes] = []  # the SET_REPORTs the host sent

    def request(self, rtype: int, req: int, value: int, index: int, length: int, out: bytes) -> tuple[int, bytes]:
        rid = value & 0xFF
        if rtype == 0xA1 and req == 1 and value >> 8 == 3:  # GET_REPORT, feature
            if rid == 0x10:
                self.offset = 0
                return 0, (bytes([0x10]) + len(self.stream).to_bytes(2, "big")).ljust(64, b"\0")[:length]
            if rid == 0x11:
                chunk = self.stream[self.offset : self.offset + 62]
                self.offset += len(chunk)
                return 0, (bytes([0x11, len(chunk)]) + chunk).ljust(64, b"\0")[:length]
            return STALL, b""
        if rtype == 0x21 and req == 9 and value >> 8 == 3 and out:  # SET_REPORT, feature
            self.requests.append(bytes(out))
            if out[0] == 0x04:
                self.raw_mode = len(out) > 1 and out[1] == 1
            return 0, b""
        return STALL, b""


class TrackerSimulator:
    """A still tracker between stations; `run` serves its reports in real time."""

    def __init__(self, server: UsbipServer, gadget: TrackerGadget, stations: list[SimStation], config: dict,
                 pose: tuple[np.ndarray, np.ndarray], seed: int = 7, sigma_t_s: float = 15e-9,
                 unplug: Sequence[tuple[float, float]] = ()) -> None:  # fmt: skip
        self.server, self.gadget, self.stations = server, gadget, stations
        self.unplug = UnplugSchedule(
            [("tracker-1", at, dur) for at, dur in unplug], {"tracker-1": _Plug(server, gadget)}
        )
        self.serial = config["device_serial_number"]
        lc = config["lighthouse_config"]
        self.cmap = lc["channelMap"]
        R, t = rotation(*pose[1]), np.asarray(pose[0], float)
        self.R = R
        imu = config["imu"]  # the IMU's axes in the device frame: plus_x, plus_z × plus_x, plus_z
        self.imu_R = np.stack([imu["plus_x"], np.cross(imu["plus_z"], imu["plus_x"]), imu["plus_z"]], -1)
        self.world = np.asarray(lc["modelPoints"]) @ R.T + t
        self.normals = np.asarray(lc["modelNormals"]) @ R.T
        self.rng = np.random.default_rng(seed)
        self.sigma_t_s = sigma_t_s
        self.counter0 = (1 << 32) - int(5 * TICK_HZ)
        self.bus = None
        self.stats = {"light_reports": 0, "imu_reports": 0, "v2_reports": 0, "hits": 0, "dropped": 0}

    def ticks(self, t: float) -> float:
        return self.counter0 + t * TICK_HZ

    def revolution(self, st: SimStation, k: int) -> list[tuple[float, int, bytes]]:
        """The items of revolution k of a station: (time s, channel, item bytes)."""
        t_sync = st.phase_s + k * st.period_s
        local = (self.world - st.position) @ rotation(*st.angles)
        d = local / np.linalg.norm(local, axis=1)[:, None]
        back = st.position - self.world  # towards the station
        # a photodiode sees a station within 70° of its normal
        facing = np.einsum("ij,ij->i", self.normals, back) > 0.35 * np.linalg.norm(back, axis=1)
        seen = facing & (d[:, 0] > math.cos(FOV_RAD))
        if not seen.any():
            return []
        a = lh2_plane_angles(d, st.cal)
        bit = st.bits[k % len(st.bits)]
        tick = round(self.ticks(t_sync))  # counts to the nearest tick, half ticks: unbiased
        out = [(t_sync, st.channel, struct.pack("<I", (tick & 0xFFFFFF) << 2 | bit << 26))]
        for s in np.nonzero(seen)[0]:
            for plane in (0, 1):
                dt = (a[s, plane] + LH2_LAG[plane]) / (2 * math.pi) * st.period_s + self.rng.normal(0, self.sigma_t_s)
                half_ticks = round(self.ticks(t_sync + dt) * 2)
                w = self.cmap[s] << 27 | ((half_ticks >> 1) & 0xFFFFFF) << 3 | (half_ticks & 1) << 2 | 2
                out.append((t_sync + dt, st.channel, struct.pack("<I", w)))
                self.stats["hits"] += 1
        return out

    def emit_light(self, due: list[tuple[float, int, bytes]]) -> None:
        """The light items now due: 0x28 reports in raw mode, else one 0x27 report."""
        if self.gadget.raw_mode:
            self._light(due)
        else:
            self.server.push(self.gadget, EP_LIGHT, bytes([0x27]) + bytes(63))
            self.stats["v2_reports"] += 1

    def emit_imu(self, t: float, samples: list[bytes]) -> None:
        """A report 0x20 of the three newest IMU samples."""
        self.server.push(self.gadget, EP_IMU, bytes([0x20]) + b"".join(samples).ljust(51, b"\0"))
        self.stats["imu_reports"] += 1

    def _light(self, items: list[tuple[float, int, bytes]]) -> None:
        """Items in time order → 0x28 reports of at most 62 bytes, a channel byte before each run."""
        packet, channel = bytearray(), None
        for _, ch, item in items:
            need = len(item) + (1 if ch != channel else 0)
            if len(packet) + need > 62:
                self._send_light(packet)
                packet, channel = bytearray(), None
            if ch != channel:
                packet.append(ch << 4 | 1)
                channel = ch
            packet += item
        if packet:
            self._send_light(packet)

    def _send_light(self, packet: bytes | bytearray) -> None:
        self.server.push(self.gadget, EP_LIGHT, bytes([0x28, len(packet)]) + bytes(packet))
        self.stats["light_reports"] += 1

    def imu_sample(self, t: float, seq: int) -> bytes:
        f = (self.R @ self.imu_R).T @ np.array([0.0, 0.0, 1.0])  # still: the specific force is up, in g, IMU frame
        counts = (f / np.array(ACC_SCALE) + np.array(ACC_BIAS) / 1000) * 8192 / 2 + self.rng.normal(0, 3.0, 3)
        gyro = self.rng.normal(0, 2.0, 3)
        return struct.pack("<6hIB", *np.round(counts).astype(int), *np.round(gyro).astype(int),
                           int(self.ticks(t)) & 0xFFFFFFFF, seq & 0xFF)  # fmt: skip

    def run(self, stop, duration_s: float | None = None, site: str = "tracker") -> None:
        t0, t0_ns = time.monotonic(), time.time_ns()
        pending: list[tuple[float, int, bytes]] = []
        next_rev = {id(st): 0 for st in self.stations}
        next_imu, next_truth, seq = 0.0, 0.0, 0
        samples: list[bytes] = []
        while not stop.is_set():
            now = time.monotonic() - t0
            if duration_s is not None and now >= duration_s:
                break
            pending += revolutions_until(self.stations, next_rev, now + 0.02, self.revolution)  # 20 ms ahead
            pending.sort(key=lambda e: e[0])
            due = [e for e in pending if e[0] <= now]
            pending = pending[len(due) :]
            if due:
                self.emit_light(due)
            while next_imu <= now:
                seq += 1
                samples = [self.imu_sample(next_imu, seq), *samples][:3]
                self.emit_imu(next_imu, samples)
                next_imu += IMU_PERIOD_S
            self.unplug.step(now, self.bus)
            if self.bus is not None and now >= next_truth:
                for s, x in enumerate(self.world):
                    publish_truth(self.bus, site, f"{self.serial}:{s}", x, t0_ns + int(now * 1e9))
                next_truth += 0.25
            self.stats["dropped"] = self.gadget.dropped
            stop.wait(0.002)


def sigma_plane(rev_hz: float, sigma_t_s: float) -> float:
    """σ of a plane angle here (rad): the hit's jitter and its count to half a tick (a uniform
    error, a count²/12), at the rotor's rate; what a capture's measured jitter gives a site
    (`lighthouse.sigma_plane`). The syncs add nothing: here the stations run at the tracker's
    rate, their periods whole thousands of ticks and their phases whole ticks, so every sync
    falls on a tick. (Counting a sync's rounding too overstated σ by 7 %: z-scores of std 0.93.)"""
    return 2 * math.pi * rev_hz * math.sqrt(sigma_t_s**2 + (0.5 / TICK_HZ) ** 2 / 12)


def lighthouse_usb_scenario(endpoint: str, seed: int = 7, unplug: Sequence[tuple[float, float]] = (),
                            gadget_cls: type[TrackerGadget] | None = None,
                            sim_cls: type[TrackerSimulator] | None = None, model: str | None = None):  # fmt: skip
    """`lvmd sim --scenario lighthouse-usb`: a tracker 0.8 m up between two LH2 stations (channels 0
    and 4), served over USB/IP on a free loopback port; the site carries the stations' poses and
    calibration (as a capture's calibrated site does) and the tracker as a body. `gadget_cls`,
    `sim_cls` and `model` make another USB face of the same tracker (sims/lighthouse_radio.py)."""
    serial = "LHR-5EA10001"
    cfg = tracker_config(serial)
    if model is not None:
        cfg["model_number"] = model
    at, turn = np.array([0.3, 0.2, 0.8]), np.array([0.12, -0.07, 0.4])  # tilted: the IMU's tilt is not zero
    places = ((0, np.array([-2.0, 1.5, 2.2])), (4, np.array([2.2, -1.4, 2.0])))
    stations = [SimStation(ch, pos, _looking_at(pos, at), CALS[k], 0x5EA10000 + ch, phase_s=0.0021 * k)
                for k, (ch, pos) in enumerate(places)]  # fmt: skip
    gadget = (gadget_cls or TrackerGadget)("1-1", 1, 2, cfg)
    server = UsbipServer([gadget])
    sim = (sim_cls or TrackerSimulator)(server, gadget, stations, cfg, (at, turn), seed, unplug=list(unplug))
    targets = {f"{serial}:{i}": [float(v) for v in p] for i, p in enumerate(cfg["lighthouse_config"]["modelPoints"])}
    imu_R = np.stack(
        [cfg["imu"]["plus_x"], np.cross(cfg["imu"]["plus_z"], cfg["imu"]["plus_x"]), cfg["imu"]["plus_z"]], -1
    )
    doc = {
        "site": {"name": "tracker", "epoch_window_s": 0.1},
        "zenoh": {"mode": "peer", "listen": [endpoint], "connect": []},
        "sensor": [
            {"id": f"lh2-{st.channel}", "system": "lighthouse", "kind": "angles",
             "position": [float(v) for v in st.position], "rotation": [float(v) for v in st.angles],
             "sigma": {"theta": 2e-5, "phi": 3e-5},
             "lighthouse": {"gen": 2, "channel": st.channel, "rev_hz": CHANNEL_HZ[st.channel], "cal": list(st.cal),
                            "sigma_plane": sigma_plane(CHANNEL_HZ[st.channel], sim.sigma_t_s)}}
            for st in stations
        ] + [{"id": f"{serial}:imu", "system": "lighthouse", "kind": "tilt", "position": [0.0, 0.0, 0.0]}],
        "body": [{"id": serial, "targets": targets, "tilt": f"{serial}:imu",
                  "tilt_rotation": [float(v) for v in angles_of(imu_R)]}],
        "device": [{"id": "tracker-1", "driver": "lighthouse-usb", "transport": f"{server.url}/1-1"}],
    }  # fmt: skip
    return doc, sim, {"tracker-1": f"{server.url}/1-1"}


class _Plug:
    """`--unplug tracker-1:AT:FOR`: the tracker's USB/IP export goes and comes back."""

    def __init__(self, server: UsbipServer, gadget: TrackerGadget) -> None:
        self.server, self.gadget = server, gadget

    def plug(self) -> None:
        self.gadget.raw_mode, self.gadget.offset = False, 0  # a device that comes back starts afresh
        self.server.plug(self.gadget)

    def unplug(self) -> None:
        self.server.unplug(self.gadget)
