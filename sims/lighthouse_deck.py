"""A Bitcraze Lighthouse deck seeing Lighthouse 2 base stations, on a pty (issue 31 item 6): its
12-byte frames (bitstream 2) as bitcraze/lighthouse-fpga documents them, written here, and each
station's factory calibration sent bit by bit as OOTX (one slow bit per revolution, its own
encoder), which the driver must decode before its angles are calibrated.

Geometry: each station's plane angles of a photodiode by lvmd.sensors.rlat.lh2_plane_angles (the
forward model, with the station's calibration), a hit time from them with `sigma_t_s` of jitter,
counted as the deck counts it: its clock runs `CLOCK_PPM` fast of the stations', each pulse's
sync offset is its own 6 MHz count (the deck finds it from the pulse's beam data; the count's
phase is the pulse's own, so its error is uniform over one count and independent from pulse to
pulse), the timestamp its 24 MHz count. Photodiodes more than `FOV_RAD` off the
station's axis are not hit. `corrupt` is the probability of a frame with a broken padding bit
(the driver must resynchronise on the next sync frame).
"""

from __future__ import annotations

import math
import struct
import time
import zlib
from dataclasses import dataclass, field

import numpy as np

from lvmd.geometry import rotation
from lvmd.sensors.lighthouse_timing import CHANNEL_HZ
from lvmd.sensors.rlat import LH2_LAG, lh2_plane_angles
from sims.transport import idle, publish_truth

FOV_RAD = math.radians(60)
CLOCK_PPM = 23.0
#: the four photodiodes of the deck, deck frame, m (a 30 × 15 mm rectangle, as the deck's)
DECK_SENSORS = np.array([[-0.015, 0.0075, 0.0], [-0.015, -0.0075, 0.0], [0.015, 0.0075, 0.0], [0.015, -0.0075, 0.0]])


def ootx_bits(payload: bytes) -> list[int]:
    """An OOTX frame bit by bit: 17 zeros and a one, then 16-bit words (length LE, payload padded
    to even, CRC-32 LE) each followed by a sync bit 1, most significant bit first."""
    body = struct.pack("<H", len(payload)) + payload + bytes(len(payload) & 1) + struct.pack("<I", zlib.crc32(payload))
    bits = [0] * 17 + [1]
    for k in range(0, len(body), 2):
        for byte in body[k : k + 2]:
            bits += [(byte >> (7 - i)) & 1 for i in range(8)]
        bits.append(1)
    return bits


def lh2_payload(station_id: int, channel: int, cal: tuple[dict, dict], up=(0, 127, 0)) -> bytes:
    """The Lighthouse 2 OOTX payload (protocol 15, 43 bytes), half floats."""

    def h(key: str) -> bytes:
        return np.array([cal[0].get(key, 0.0), cal[1].get(key, 0.0)], "<f2").tobytes()

    return (struct.pack("<HI", (0x20 << 6) | 15, station_id) + h("phase") + h("tilt") + bytes([1, 0]) + h("curve")
            + struct.pack("<3b", *up) + h("gibphase") + h("gibmag") + bytes([0x80 | channel, 0]) + h("ogeephase")
            + h("ogeemag") + struct.pack("<H", 0))  # fmt: skip


@dataclass
class SimStation:
    channel: int
    position: np.ndarray  # m, world
    angles: np.ndarray  # (ω, φ, κ): the station frame (x ahead, z up) in the world
    cal: tuple[dict, dict]
    station_id: int
    phase_s: float = 0.0
    bits: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        # what a station broadcasts is its calibration: half floats
        self.cal = tuple({k: float(np.float16(v)) for k, v in c.items()} for c in self.cal)  # type: ignore[assignment]
        self.bits = ootx_bits(lh2_payload(self.station_id, self.channel, self.cal))

    @property
    def period_s(self) -> float:
        return round(48e6 / CHANNEL_HZ[self.channel], -3) / 48e6


def revolutions_until(stations: list[SimStation], next_rev: dict[int, int], until_s: float, revolution) -> list:
    """Every station's revolutions that start before `until_s` and were not made yet (`next_rev`:
    each station's next revolution number, advanced here), made by `revolution(station, k)`."""
    out: list = []
    for st in stations:
        while st.phase_s + next_rev[id(st)] * st.period_s < until_s:
            out += revolution(st, next_rev[id(st)])
            next_rev[id(st)] += 1
    return out


def frame(sensor: int, npoly: int, width: int, offset: int, beam: int, timestamp: int) -> bytes:
    w0 = (sensor & 3) | (npoly & 0x3F) << 2 | (width & 0xFFFF) << 8
    return b"".join(int(w).to_bytes(3, "little") for w in (w0, offset & 0x1FFFF, beam & 0x1FFFF, timestamp & 0xFFFFFF))


class DeckSimulator:
    def __init__(self, stations: list[SimStation], deck_pose: tuple[np.ndarray, np.ndarray], port, deck: str = "deck-1",
                 seed: int = 7, corrupt: float = 0.0, sigma_t_s: float = 20e-9) -> None:  # fmt: skip
        self.stations, self.port, self.deck = stations, port, deck
        R, t = rotation(*deck_pose[1]), np.asarray(deck_pose[0], float)
        self.world = DECK_SENSORS @ R.T + t  # the photodiodes in the world
        self.rng = np.random.default_rng(seed)
        self.corrupt, self.sigma_t_s = corrupt, sigma_t_s
        self.bus = None
        self.stats = {"frames": 0, "sync_frames": 0, "corrupted": 0}

    def revolution(self, st: SimStation, k: int) -> list[tuple[float, bytes]]:
        """The frames of revolution k of a station: (time s, bytes)."""
        t_sync = st.phase_s + k * st.period_s
        bit = st.bits[k % len(st.bits)]
        R = rotation(*st.angles)
        local = (self.world - st.position) @ R
        d = local / np.linalg.norm(local, axis=1)[:, None]
        a = lh2_plane_angles(d, st.cal)
        out = []
        for s in range(len(d)):
            if d[s, 0] < math.cos(FOV_RAD):
                continue
            for plane in (0, 1):
                dt = (a[s, plane] + LH2_LAG[plane]) / (2 * math.pi) * st.period_s + self.rng.normal(0, self.sigma_t_s)
                t = t_sync + dt
                deck = 1 + CLOCK_PPM * 1e-6  # the deck's clock against the stations'
                # each pulse's offset is found from its own beam data (the deck's readme): its 6 MHz
                # count, at a sampling phase of its own
                offset = math.floor((t - t_sync) * deck * 6e6 + self.rng.random())
                f = frame(s, st.channel << 1 | bit, 0x140, offset, int(self.rng.integers(1 << 17)),
                          math.floor(t * deck * 24e6))  # fmt: skip
                if self.rng.random() < self.corrupt:
                    f = f[:5] + bytes([f[5] | 0x80]) + f[6:]
                    self.stats["corrupted"] += 1
                out.append((t, f))
        return out

    def run(self, stop, duration_s: float | None = None, site: str = "deck") -> None:
        self.port.plug()
        t0, t0_ns = time.monotonic(), time.time_ns()
        events: list[tuple[float, bytes]] = []
        next_rev = {id(st): 0 for st in self.stations}
        next_sync, next_truth = 0.0, 0.0
        while not stop.is_set():
            now = time.monotonic() - t0
            if duration_s is not None and now >= duration_s:
                break
            events += revolutions_until(self.stations, next_rev, now + 0.04, self.revolution)  # 40 ms ahead
            events.sort(key=lambda e: e[0])
            out = bytearray()
            while events and events[0][0] <= now:
                out += events.pop(0)[1]
                self.stats["frames"] += 1
            if now >= next_sync:  # twice a second, the frame boundary
                out += b"\xff" * 12
                self.stats["sync_frames"] += 1
                next_sync += 0.5
            if out:
                self.port.write(bytes(out))
            if self.bus is not None and now >= next_truth:
                for s, x in enumerate(self.world):
                    publish_truth(self.bus, site, f"{self.deck}:{s}", x, t0_ns + int(now * 1e9))
                next_truth += 0.25
            idle(stop, [self.port], 0.002)
        self.port.unplug()


#: two stations' factory calibrations, of the size the shared captures' stations broadcast
CALS = (
    ({"phase": 0.0, "tilt": -0.048, "curve": 0.12, "gibphase": 2.4, "gibmag": -0.004, "ogeephase": 0.6,
      "ogeemag": -0.18},
     {"phase": -0.004, "tilt": 0.045, "curve": 0.3, "gibphase": 2.7, "gibmag": -0.003, "ogeephase": 1.2,
      "ogeemag": -0.2}),
    ({"phase": 0.0, "tilt": -0.05, "curve": -0.06, "gibphase": 2.5, "gibmag": -0.0035, "ogeephase": 0.8,
      "ogeemag": -0.21},
     {"phase": -0.002, "tilt": 0.044, "curve": 0.29, "gibphase": 2.6, "gibmag": -0.0026, "ogeephase": 1.6,
      "ogeemag": -0.19}),
)  # fmt: skip


def _looking_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    from lvmd.geometry import angles_of

    x = (target - position) / np.linalg.norm(target - position)
    z = np.array([0.0, 0.0, 1.0]) - x[2] * x
    z /= np.linalg.norm(z)
    return angles_of(np.stack([x, np.cross(z, x), z], -1))


def lighthouse_deck_scenario(directory: str, endpoint: str, seed: int = 7, corrupt: float = 1e-4):
    """`lvmd sim --scenario lighthouse-deck`: a deck 0.8 m up between two LH2 stations (channels
    0 and 4) on a pty; the site knows the stations' poses and their calibration, as a site from a
    capture carries it (without it, the driver decodes it from the OOTX bits the stations send)."""
    import os

    from sims.transport import PtyPort

    deck_at = np.array([0.3, 0.2, 0.8])
    stations = []
    for k, (ch, pos) in enumerate(((0, np.array([-2.0, 1.5, 2.2])), (4, np.array([2.2, -1.4, 2.0])))):
        stations.append(SimStation(ch, pos, _looking_at(pos, deck_at), CALS[k], 0xA4DB0000 + ch, phase_s=0.003 * k))
    port = PtyPort(os.path.join(directory, "deck-1"))
    sim = DeckSimulator(stations, (deck_at, np.zeros(3)), port, "deck-1", seed, corrupt)
    doc = {
        "site": {"name": "deck", "epoch_window_s": 0.02},
        "zenoh": {"mode": "peer", "listen": [endpoint], "connect": []},
        "sensor": [
            {
                "id": f"lh2-{st.channel}",
                "system": "lighthouse",
                "kind": "angles",
                "position": [float(v) for v in st.position],
                "rotation": [float(v) for v in st.angles],
                "sigma": {"theta": 2e-5, "phi": 3e-5},
                "lighthouse": {"gen": 2, "channel": st.channel, "rev_hz": CHANNEL_HZ[st.channel], "cal": list(st.cal)},
            }
            for st in stations
        ],
        "device": [{"id": "deck-1", "driver": "lighthouse-deck", "transport": port.link_path}],
    }
    return doc, sim, {"deck-1": port.link_path}
