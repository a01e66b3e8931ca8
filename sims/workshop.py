"""Scenario `workshop`: every instrument family around one hand-held probe, in one process.

The MScMS-I room (6 × 5 m, 3 m ceiling) with the Cricket probe (A, B, tip V; d_AB 450 mm):
- 16 Cricket beacons on the ceiling, listeners at A and B (two ptys);
- 2 laser trackers measuring a reflector at A: one GeoCOM (pty), one emScon (TCP);
- 4 rotary-laser transmitters, photodiodes at A and B on one CAN receiver node (socketcand);
- 12 IR cameras seeing a marker at A: 11 Wii Remotes (HID report streams), 1 PixArt module (pty);
- a CiA 410 inclinometer and a Bosch MM7.10 on the probe (a second socketcand bus).
All simulators follow one probe motion (held still, moved slowly, held still …), so the daemon's
fused A combines every family that measures positions; tilt is published (not fused yet).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from lvmd.geometry import rotation
from lvmd.sensors.camera import CameraModel
from sims import emscon, geocom
from sims.cricket import CricketSimulator, mscms1_world
from sims.cricket import site_document as cricket_site
from sims.inclinometers import TiltSimulator
from sims.pixart_serial import PixartSerialSimulator
from sims.rlat import RlatNetwork, RlatSimulator, SimTransmitter
from sims.socketcand import SocketcandServer
from sims.transport import PtyPort, TcpPort, run_all
from sims.wiimote import WiimoteCamera, WiimoteSimulator
from sims.world import ProbeMotion

CAMERA = {
    "size": [1024, 768],
    "f": [1236.0, 1236.0],
    "c": [512.0, 384.0],
    "skew": 0.0,
    "k": [0.0, 0.0, 0.0, 0.0, 0.0],
    "sigma_px": 0.5,
}


def _look_at(C, target) -> np.ndarray:
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross([0, 0, 1.0], z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _angles_of(R) -> list[float]:
    """(ω, φ, κ) of R = Rx(ω) Ry(φ) Rz(κ) (seed 000 eq. 6)."""
    return [float(math.atan2(-R[1, 2], R[2, 2])), float(math.asin(R[0, 2])), float(math.atan2(-R[0, 1], R[0, 0]))]


class _Tilt:
    """Roll and pitch of the probe axis, for the inclinometer simulators."""

    def __init__(self, motion) -> None:
        self.motion = motion

    def at(self, t: float) -> tuple[float, float]:
        ax = self.motion.pose(t).axis
        return math.atan2(ax[1], ax[2]), math.atan2(-ax[0], math.hypot(ax[1], ax[2]))


class WorkshopRunner:
    def __init__(self, sims: list, truth_sim) -> None:
        self.sims, self.truth_sim = sims, truth_sim
        self._bus = None

    @property
    def bus(self):
        return self._bus

    @bus.setter
    def bus(self, b) -> None:
        self._bus = b
        self.truth_sim.bus = b  # one source of truth for A, B, V

    @property
    def stats(self) -> dict:
        return {type(s).__name__ + f"-{i}": getattr(s, "stats", {}) for i, s in enumerate(self.sims)}

    def run(self, stop, duration_s=None, site="workshop") -> None:
        run_all(self.sims, stop, duration_s, site)


#: (GeoCOM Hz, emScon Hz, camera Hz): the book's test rates, and the devices' full rates. GeoCOM is
#: request/response at 115200 Bd (≈ 110 bytes a cycle ≈ 10 ms), so ≈ 100 Hz is its ceiling; an
#: emScon tracker streams 1 kHz; the PixArt chip does 100 Hz.
RATES = {"book": (20.0, 20.0, 50.0), "full": (100.0, 1000.0, 100.0)}


@dataclass
class _Build:
    """What the parts of the workshop share while it is built: the site document, the simulators."""

    directory: str
    seed: int
    clean: bool
    motion: ProbeMotion
    doc: dict
    sims: list = field(default_factory=list)

    def A(self, t: float) -> np.ndarray:
        return self.motion.pose(t).A


#: The `[fusion]` of the workshop's site (issue 34 item 6): the probe moves most of the time (a
#: 0.6 m step at 20 mm/s after each 8 s hold), and an epoch of 22–24 sensors read at different
#: instants then fails D3 by hundreds of the trackers' σ. Tracked (docs/fusion-modes.md), at the
#: default dynamic_accel, 45 s of the demo gave 446 tips: all accepted, 99.8 % inside their 3σ
#: ellipsoid, median error 0.51 mm (epoch mode: 17.9 % accepted, none while moving;
#: benchmarks/demo_verdicts.py). Five tips a second per target keep the demo's terminal readable.
TRACKED = {"targets": {"A": "dynamic", "B": "dynamic"}, "dynamic_rate_hz": 5.0}


def build(
    directory: str,
    endpoint: str,
    seed: int = 7,
    clean: bool = False,
    rates: str = "book",
    motion=None,
    name="workshop",
    tracked: bool = False,
):
    """The workshop's simulators and its site document (module docstring); `rates` of RATES;
    `motion`: how the probe moves (a ProbeMotion; default a random walk of holds); `tracked`: the
    site's probe targets in dynamic mode (TRACKED)."""
    r_geocom, r_emscon, r_camera = RATES[rates]
    world = mscms1_world(seed=seed, clean=clean, motion=motion)
    cricket = CricketSimulator(world, directory)
    doc = cricket_site(world, cricket.transports(), name=name, endpoint=endpoint)
    b = _Build(directory, seed, clean, world.motion, doc, [cricket])
    _laser_trackers(b, r_geocom, r_emscon)
    _rotary_lasers(b)
    _cameras(b, r_camera)
    _inclinometers(b)
    for s in doc["sensor"]:
        s.setdefault("driver", "cricket")
    if tracked:
        doc["fusion"] = {**doc.get("fusion", {}), **TRACKED}
    transports = {d["id"]: d["transport"] for d in doc["device"]}
    return doc, WorkshopRunner(b.sims, cricket), transports, b


def _laser_trackers(b: _Build, r_geocom: float, r_emscon: float) -> None:
    # laser trackers: GeoCOM on a pty, emScon on TCP, both on the reflector at A
    for k, (pos, kappa) in enumerate((((-2.0, 2.5, 1.5), 0.0), ((8.0, 2.4, 1.6), math.pi))):
        sid = f"lt-{k + 1}"
        s_ang = 18e-6 / 2 / 5.0
        b.doc["sensor"].append(
            {
                "id": sid,
                "system": f"LT{k + 1}",
                "kind": "hybrid",
                "position": list(pos),
                "rotation": [0.0, 0.0, kappa],
                "sigma": {"d": 10e-6, "d_rel": 0.55e-6, "theta": s_ang, "phi": s_ang},
                "driver": "geocom" if k == 0 else "emscon",
            }
        )
        if k == 0:
            port = PtyPort(os.path.join(b.directory, "geocom-1"))
            inst = geocom.GeoComInstrument(
                np.array(pos),
                rotation(0, 0, kappa),
                b.A,
                seed=b.seed + 11,
                faults=geocom.Faults() if b.clean else geocom.Faults.realistic(),
            )
            b.sims.append(geocom.GeoComSimulator(inst, port))
            b.doc["device"].append(
                {
                    "id": "geocom-1",
                    "driver": "geocom",
                    "transport": port.link_path,
                    "sensor": sid,
                    "target": "A",
                    "rate_hz": r_geocom,
                    "timeout_s": 0.5,
                    "full": True,
                }
            )
        else:
            tcp = TcpPort()
            tcp.plug()
            tr = emscon.Tracker(
                np.array(pos),
                rotation(0, 0, kappa),
                b.A,
                seed=b.seed + 12,
                faults=emscon.TrackerFaults() if b.clean else emscon.TrackerFaults.realistic(),
            )
            b.sims.append(emscon.EmsconSimulator(tr, tcp))
            b.doc["device"].append(
                {
                    "id": "emscon-1",
                    "driver": "emscon",
                    "transport": tcp.url,
                    "sensor": sid,
                    "target": "A",
                    "rate_hz": r_emscon,
                    "timeout_s": 0.5,
                }
            )


def _rotary_lasers(b: _Build) -> None:
    # rotary lasers: four transmitters around the room, photodiodes at A and B
    rng = np.random.default_rng(b.seed)
    txs = []
    for k, (pos, hz) in enumerate(
        zip(
            ((-1.0, -1.0, 2.2), (7.0, -0.5, 1.6), (6.5, 6.0, 2.4), (-0.5, 5.5, 1.4)),
            (49.2, 50.0, 50.9, 51.7),
            strict=True,
        )
    ):
        txs.append(
            SimTransmitter(
                f"tx-{k + 1}",
                np.array(pos),
                (rng.normal(0, 0.01), rng.normal(0, 0.01), rng.uniform(-3, 3)),
                hz,
                (math.radians(30 + rng.normal(0, 0.5)), math.radians(-30 + rng.normal(0, 0.5))),
                (0.0, math.radians(90 + rng.normal(0, 1.0))),
                phase_s=rng.uniform(0, 1 / hz),
            )
        )
    net = RlatNetwork(
        txs,
        np.zeros(3),
        np.array([0, 0, 1.0]),
        d_AB=b.motion.d_AB,
        d_AV=b.motion.d_AV,
        seed=b.seed,
        occlusion=0.0 if b.clean else 0.01,
        pose=lambda t: (b.motion.pose(t).A, b.motion.pose(t).axis),
    )
    can1 = SocketcandServer()
    can1.plug()
    b.sims.append(RlatSimulator(net, can1))
    for tx in txs:
        b.doc["sensor"].append(
            {
                "id": tx.sensor_id,
                "system": tx.sensor_id,
                "kind": "angles",
                "position": [float(v) for v in tx.position],
                "rotation": [float(a) for a in tx.angles],
                "sigma": {"theta": 1e-5, "phi": 1e-5},
                "driver": "rlat-can",
                "rlat": {"rev_hz": tx.rev_hz, "tilt": list(tx.tilt), "beta": list(tx.gamma)},
            }
        )
    b.doc["device"].append(
        {
            "id": "rlat-1",
            "driver": "rlat-can",
            "transport": can1.url,
            "node_id": 1,
            "targets": ["A", "B"],
            "sigma_t_s": net.sigma_t,
        }
    )


def _cameras(b: _Build, r_camera: float) -> None:
    # IR cameras: 12 around the room at 2.8 m, looking at the middle of the working volume
    model = CameraModel.from_params(CAMERA)
    for k in range(12):
        a = 2 * math.pi * k / 12
        C = np.array([3.0 + 3.4 * math.cos(a), 2.5 + 2.9 * math.sin(a), 2.8])
        R = _look_at(C, [3.0, 2.5, 1.6])
        sid = f"cam-{k + 1:02d}"
        # 50 Hz, unsynchronised, as in the book's MScMS-II tests (book §3.3.4; the chip can do 100 Hz)
        cam = WiimoteCamera(C, R, model, b.A, marker_diameter=0.040, rate_hz=r_camera, seed=b.seed + 100 + k)
        driver = "pixart-serial" if k == 11 else "wiimote"
        b.doc["sensor"].append(
            {
                "id": sid,
                "system": "MScMS-II",
                "kind": "angles",
                "position": [float(v) for v in C],
                "rotation": _angles_of(R),
                "sigma": {"theta": 1e-3, "phi": 1e-3},
                "camera": CAMERA,
                "driver": driver,
            }
        )
        if k == 11:
            port = PtyPort(os.path.join(b.directory, "pixart-1"))
            b.sims.append(PixartSerialSimulator(cam, port))
            b.doc["device"].append(
                {"id": "pixart-1", "driver": driver, "transport": port.link_path, "sensor": sid, "target": "A"}
            )
        else:
            sim = WiimoteSimulator(cam)
            sim.plug()
            b.sims.append(sim)
            b.doc["device"].append(
                {"id": f"wii-{k + 1:02d}", "driver": driver, "transport": sim.url, "sensor": sid, "target": "A"}
            )


def _inclinometers(b: _Build) -> None:
    # probe inclinometers on their own CAN bus
    can2 = SocketcandServer()
    can2.plug()
    b.sims.append(TiltSimulator(can2, motion=_Tilt(b.motion)))
    b.doc["sensor"] += [
        {
            "id": "incl-1",
            "system": "probe",
            "kind": "tilt",
            "position": [0.0, 0.0, 0.0],
            "driver": "cia410",
            "inclinometer": {"resolution_deg": 0.01, "sigma_rad": math.radians(0.01)},
        },
        {
            "id": "imu-1",
            "system": "probe",
            "kind": "tilt",
            "position": [0.0, 0.0, 0.0],
            "driver": "mm7",
            "imu": {"sigma_g": 0.002},
        },
    ]
    b.doc["device"] += [
        {"id": "cia410-1", "driver": "cia410", "transport": can2.url, "sensor": "incl-1", "node_id": 16, "target": "A"},
        {"id": "mm7-1", "driver": "mm7", "transport": can2.url, "sensor": "imu-1", "target": "A"},
    ]
