"""Simulated MIT Cricket v2 listeners on a probe under a ceiling network of beacons (MScMS-I).

World and error model (book §3.2, §7.2; digest book_ch1-3 §5.2):
- each beacon starts a ranging cycle every U(150, 350) ms; the RF channel is shared: a beacon that
  finds it busy defers (carrier sense), two beacons starting within `collision_s` of each other
  collide and neither is heard;
- the ultrasound link works within d ≤ 6 m and within a range-dependent half-angle λ(d) of both
  transducers' faces: 60° up to 1.5 m and 45° at 3.5 m (book Table 7.3: links at θ = 60° exist only
  for d ≤ 1.5 m, at 45° only for d ≤ 3.5 m), 40° at 6 m (the 80° opening cone of book §3.2);
  linear in between (book §4: the cone narrows with range);
- TOF = d / c(T) + ε, ε ~ N(0, σ) with σ = `sigma_m` / c (a few mm, book §8.7.1: < 5 mm);
- late-cycle threshold errors of +k·25 µs (≈ 8.5 mm), k ∈ 1..4, more likely with attenuation
  (book §7.2.1.2), and rare reflection outliers of +30…150 mm; both can be switched off;
- DR is printed as an integer number of µs, as the unit does.

Bytes: each listener is a pty that prints the real format-3 lines and answers `G CF`. The
simulator formats its own bytes and never imports the driver.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from sims.transport import PtyPort, idle, publish_truth
from sims.unplug import UnplugSchedule
from sims.world import Beacon, ProbeMotion, mscms1_beacons, sound_speed_air

US_PERIOD_US = 25.0  # 40 kHz carrier: one late cycle is 25 µs
LAMBDA_D = (0.0, 1.5, 3.5, 6.0)
LAMBDA_DEG = (60.0, 60.0, 45.0, 40.0)


def _unit_clip(c: float) -> float:
    return -1.0 if c < -1.0 else 1.0 if c > 1.0 else c


def half_angle_rad(d: float) -> float:
    """λ(d), the ultrasound link's half-angle at range d (see module docstring)."""
    return math.radians(float(np.interp(d, LAMBDA_D, LAMBDA_DEG)))


@dataclass
class CricketErrorModel:
    sigma_m: float = 0.003
    T_C: float = 21.0
    d_max: float = 6.0
    interval_s: tuple[float, float] = (0.150, 0.350)
    busy_s: float = 0.012  # RF packet + ultrasound flight: the channel is taken this long
    collision_s: float = 0.0005  # starts closer than this collide
    collisions: bool = True
    late_cycle: bool = True
    reflections: bool = True
    p_reflection: float = 0.01
    line_latency_s: float = 0.001  # listener processing before the line goes out

    @property
    def sigma_us(self) -> float:
        return self.sigma_m / sound_speed_air(self.T_C) * 1e6

    def stated_sigma_m(self) -> float:
        """σ of the distance as a site should state it: the noise plus 1 µs rounding of DR."""
        c = sound_speed_air(self.T_C)
        return math.sqrt(self.sigma_m**2 + (c * 1e-6) ** 2 / 12.0)


@dataclass
class Listener:
    device_id: str
    target: str  # "A" or "B"
    unique_id: str
    boot_offset_s: float  # listener uptime when the simulation starts


@dataclass
class RangeLine:
    t: float  # simulation time the line leaves the listener, s
    listener: str
    beacon: str
    line: bytes


@dataclass
class CricketWorld:
    """Beacon schedules and the probe; `advance` yields the lines in time order."""

    beacons: list[Beacon]
    listeners: list[Listener]
    motion: ProbeMotion
    model: CricketErrorModel = field(default_factory=CricketErrorModel)
    seed: int = 7
    space_id: str = "LVMD-1"

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        _lo, hi = self.model.interval_s
        self._next = {b.sensor_id: self.rng.uniform(0, hi) for b in self.beacons}
        self._busy_until = -1.0
        self._t = 0.0
        self.stats = {"cycles": 0, "collisions": 0, "deferred": 0, "heard": 0, "late": 0, "reflections": 0}

    def _listener_pos(self, pose, target: str) -> np.ndarray:
        return pose.A if target == "A" else pose.B

    def advance(self, t_end: float) -> list[RangeLine]:
        """All lines whose ranging cycle starts before `t_end`, sorted by output time."""
        out: list[RangeLine] = []
        lo, hi = self.model.interval_s
        by_id = {b.sensor_id: b for b in self.beacons}
        while True:
            sid, t = min(self._next.items(), key=lambda kv: kv[1])
            if t >= t_end:
                break
            if t < self._busy_until:  # carrier sense: wait for the channel, then a random back-off
                self._next[sid] = self._busy_until + self.rng.uniform(0, 0.020)
                self.stats["deferred"] += 1
                continue
            rivals = [s for s, tt in self._next.items() if s != sid and 0 <= tt - t < self.model.collision_s]
            self.stats["cycles"] += 1
            if rivals and self.model.collisions:
                self.stats["collisions"] += 1 + len(rivals)
                for s in [sid, *rivals]:
                    self._next[s] = t + self.rng.uniform(lo, hi)
                self._busy_until = t + self.model.busy_s
                continue
            self._busy_until = t + self.model.busy_s
            self._next[sid] = t + self.rng.uniform(lo, hi)
            out.extend(self._range(by_id[sid], t))
        self._t = t_end
        out.sort(key=lambda r: r.t)
        return out

    def link(self, beacon: Beacon, p: np.ndarray, axis: np.ndarray) -> tuple[float, float, float, float] | None:
        """(d, λ(d), off-axis angle at the beacon, at the listener) if the ultrasound gets from the
        beacon to a listener at p facing `axis` (module docstring), else None."""
        v = p - beacon.position
        d = math.sqrt(float(v @ v))
        if d > self.model.d_max or d <= 0:
            return None
        lam = half_angle_rad(d)
        ang_b = math.acos(_unit_clip(float(v @ beacon.boresight) / d))
        ang_l = math.acos(_unit_clip(-float(v @ axis) / d))
        return None if max(ang_b, ang_l) > lam else (d, lam, ang_b, ang_l)

    def _range(self, beacon: Beacon, t: float) -> list[RangeLine]:
        m = self.model
        c = sound_speed_air(m.T_C)
        pose = self.motion.pose(t)
        lines = []
        for lst in self.listeners:
            p = self._listener_pos(pose, lst.target)
            link = self.link(beacon, p, pose.axis)
            if link is None:
                continue
            d, lam, ang_b, ang_l = link
            tof_us = d / c * 1e6 + self.rng.normal(0.0, m.sigma_us)
            if m.late_cycle:
                attenuation = (d / m.d_max) * (max(ang_b, ang_l) / lam)
                if self.rng.random() < 0.02 + 0.10 * attenuation:
                    tof_us += US_PERIOD_US * int(self.rng.integers(1, 5))
                    self.stats["late"] += 1
            if m.reflections and self.rng.random() < m.p_reflection:
                tof_us += self.rng.uniform(0.030, 0.150) / c * 1e6
                self.stats["reflections"] += 1
            dr = round(tof_us)
            t_out = t + dr * 1e-6 + m.line_latency_s
            lines.append(RangeLine(t_out, lst.device_id, beacon.sensor_id, self.format3(lst, beacon, dr, t_out)))
            self.stats["heard"] += 1
        return lines

    def format3(self, lst: Listener, beacon: Beacon, dr_us: int, t_out: float) -> bytes:
        """`VR=2.0,ID=…,SP=…,DB=…,DR=…,TM=…,TS=…` (Cricket v2 manual, output format 3)."""
        db_cm = round(dr_us * 1e-6 * 344.0 * 100)  # the unit's own distance, fixed 344 m/s
        tm = dr_us + 550  # TM: kept raw by the driver (meaning unverified)
        ts = int((lst.boot_offset_s + t_out) * 1000) % (1 << 32)
        return (f"VR=2.0,ID={beacon.unique_id},SP={self.space_id},DB={db_cm},DR={dr_us},TM={tm},TS={ts}\r\n").encode(
            "ascii"
        )

    def cf_report(self, lst: Listener, t: float) -> bytes:
        """The `G CF` configuration report, laid out as in the Cricket v2 manual."""
        up = int(lst.boot_offset_s + t)
        rows = [
            "Cricket configuration:",
            "Software version: 2.0",
            "Mode: Listener",
            f"Unique id: {lst.unique_id}",
            f"Space id: {self.space_id}",
            f"Uptime: {up // 3600:02d}:{up // 60 % 60:02d}:{up % 60:02d}",
            "Ultrasound attenuation time(us): 45000",
            "Timer Offset(us): 550",
            "Minimum beacon interval(ms): 150",
            "Maximum beacon interval(ms): 350",
            "Average beacon interval(ms): 250",
            "Compensation value(us): 48",
            "Distance Units: Metric",
            "Local temperature value (Celsius): disabled",
            "Speed of sound value(m/s): not used",
            "Test switch status: Off",
            "Event output format: 3",
            "Output variable(s): VR ID DB DR SP TM TS",
        ]
        return ("G CF\r\n" + "\r\n".join(rows) + "\r\n").encode("ascii")


def mscms1_world(seed: int = 7, clean: bool = False, motion: ProbeMotion | None = None) -> CricketWorld:
    """Book §3.2 MScMS-I: 16 ceiling beacons, probe with listeners A and B. `clean` switches off
    late-cycle errors and reflections (collisions stay: they only lose lines)."""
    model = CricketErrorModel()
    if clean:
        model.late_cycle = False
        model.reflections = False
    listeners = [
        Listener("cricket-A", "A", "1:c8:6a:b3:a:0:0:dc", 3600.0),
        Listener("cricket-B", "B", "1:c8:6a:b4:a:0:0:de", 3725.0),
    ]
    return CricketWorld(mscms1_beacons(), listeners, motion or ProbeMotion(seed=seed), model, seed=seed)


def site_document(
    world: CricketWorld,
    transports: dict[str, str],
    name: str = "mscms1",
    endpoint: str = "tcp/127.0.0.1:7447",
    epoch_window_s: float = 0.4,
) -> dict:
    """The site file that points a daemon at this simulation (DESIGN.md §7 plus `[[device]]`)."""
    sigma = world.model.stated_sigma_m()
    doc: dict = {
        "site": {"name": name, "epoch_window_s": epoch_window_s},
        "zenoh": {"mode": "peer", "listen": [endpoint], "connect": []},
        "diagnostics": {"alpha": 0.01, "dof_mode": "redundancy"},
        "sensor": [],
        "device": [],
    }
    if isinstance(world.motion, ProbeMotion):  # the hand-held probe (an artefact has no tip)
        doc["probe"] = [
            {
                "id": "probe-1",
                "targets": ["A", "B"],
                "tip": "V",
                "d_AB": world.motion.d_AB,
                "d_AV": world.motion.d_AV,
                "sigma_d_AB": 1e-5,
                "sigma_d_AV": 1e-5,
            }
        ]
    for b in world.beacons:
        doc["sensor"].append(
            {
                "id": b.sensor_id,
                "system": b.sensor_id,
                "kind": "distance",
                "position": [float(v) for v in b.position],
                "rotation": list(b.rotation),
                "sigma": {"d": round(sigma, 9), "d_rel": 0.0},
                "ultrasound": {"beacon_id": b.unique_id, "offset_us": 0.0, "T_C": world.model.T_C},
            }
        )
    for lst in world.listeners:
        doc["device"].append(
            {"id": lst.device_id, "driver": "cricket", "transport": transports[lst.device_id], "target": lst.target}
        )
    return doc


class CricketSimulator:
    """Serves a CricketWorld in real time: one pty per listener, truth on the bus.

    `unplug` is a list of (device_id, at_s, for_s): the device's pty disappears at `at_s` and a new
    one appears behind the same path `for_s` later (a pulled and re-inserted USB-serial adapter)."""

    def __init__(
        self,
        world: CricketWorld,
        directory: str,
        bus=None,
        unplug: list[tuple[str, float, float]] | None = None,
        truth_hz: float = 20.0,
    ) -> None:
        self.world = world
        self.ports = {lst.device_id: PtyPort(os.path.join(directory, lst.device_id)) for lst in world.listeners}
        self.bus = bus
        self.unplug = list(unplug or [])
        self.truth_period = 1.0 / truth_hz
        self.listener = {lst.device_id: lst for lst in world.listeners}

    def transports(self) -> dict[str, str]:
        return {dev: port.link_path for dev, port in self.ports.items()}

    def _truth(self, t: float, t_ns: int, site: str) -> None:
        pose = self.world.motion.pose(t)
        points = getattr(pose, "points", None) or {"A": pose.A, "B": pose.B, "V": pose.V}  # an artefact's, a probe's
        for target, x in points.items():
            publish_truth(self.bus, site, target, x, t_ns, moving=pose.moving)

    def run(self, stop, duration_s: float | None = None, site: str = "mscms1", t0_ns: int | None = None) -> None:
        import time as _time

        for port in self.ports.values():
            port.plug()
        t0 = _time.monotonic()
        t0_ns = t0_ns or _time.time_ns()
        pending: list[RangeLine] = []
        next_truth = 0.0
        schedule = UnplugSchedule(self.unplug, self.ports)
        while not stop.is_set():
            t = _time.monotonic() - t0
            if duration_s is not None and t >= duration_s:
                break
            schedule.step(t, self.bus)
            pending.extend(self.world.advance(t + 0.05))
            pending.sort(key=lambda r: r.t)
            while pending and pending[0].t <= t:
                r = pending.pop(0)
                self.ports[r.listener].write(r.line)
            for dev, port in self.ports.items():
                for cmd in port.read_commands():
                    if cmd.upper().replace(" ", "") == "GCF":
                        port.write(self.world.cf_report(self.listener[dev], t))
            if self.bus is not None and t >= next_truth:
                self._truth(t, t0_ns + int(t * 1e9), site)
                next_truth += self.truth_period
            # the world is advanced 50 ms ahead: every line due before the next wake is pending
            due = min(pending[0].t if pending else math.inf, next_truth if self.bus is not None else math.inf)
            idle(stop, self.ports.values(), due - (_time.monotonic() - t0))
        for port in self.ports.values():
            port.unplug()


class CricketRunner:
    """The scenario runner of a Cricket simulation: its bus, its world's stats, run."""

    def __init__(self, sim, world) -> None:
        self.sim, self.world = sim, world

    @property
    def bus(self):
        return self.sim.bus

    @bus.setter
    def bus(self, b) -> None:
        self.sim.bus = b

    @property
    def stats(self):
        return self.world.stats

    def run(self, stop, duration_s=None, site="mscms1") -> None:
        self.sim.run(stop, duration_s=duration_s, site=site)
