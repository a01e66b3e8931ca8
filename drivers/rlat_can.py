"""R-LAT (rotary-laser) receiver node on CAN: pulse events → (θ, φ) per transmitter.

Frame protocol: docs/protocols/rlat-can.md (ours). Transmitters are identified by their revolution
period, fan pulses are associated to transmitters by the stability of their head angle over
revolutions, and each revolution becomes an `angles` observation by the planar-fan model of
lvmd/sensors/rlat.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import can
import numpy as np

from drivers.can_base import CanDriver
from drivers.options import REQUIRED, Option, in_range, non_empty, positive
from lvmd.model import UNSTAMPED, Observation
from lvmd.sensors.rlat import Transmitter

TICK_S = 1.0 / 24e6
WRAP = 1 << 40
KIND_STROBE, KIND_FAN = 0, 1


@dataclass
class PulseEvent:
    diode: int
    kind: int
    seq: int
    width_ticks: int
    ticks: int


def decode_pulse(data: bytes) -> PulseEvent:
    if len(data) != 8:
        raise ValueError(f"pulse event of {len(data)} bytes, expected 8")
    b0 = data[0]
    kind = (b0 >> 2) & 3
    if kind > KIND_FAN:
        raise ValueError(f"reserved pulse kind {kind}")
    return PulseEvent(b0 & 3, kind, b0 >> 4, int.from_bytes(data[1:3], "little"), int.from_bytes(data[3:8], "little"))


@dataclass
class _Track:
    """One transmitter as seen by one photodiode."""

    t_strobe: float  # the last strobe, node time (s)
    period: float  # the revolution period, smoothed (s)
    pulses: list[tuple[float, float]] = field(default_factory=list)  # (ψ, t) this revolution
    lock: tuple[float, float] | None = None  # ψ of fan 1 and fan 2
    candidates: list[tuple[float, float, int]] = field(default_factory=list)
    misses: int = 0
    published: bool = False  # this revolution's observation is out (published as its fans were decided)
    decide_psi: float = math.inf  # ψ past which this revolution's locked fans are decided (inf: at its end)


def _dpsi(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


class RlatCanDriver(CanDriver):
    """Options: `node_id` (1), `targets` (photodiode index → target id), `sigma_t_s` (30e-9; the
    timestamp quantisation is added),
    `period_tol_s` (20e-6), `lock_deg` (0.5), `track_deg` (0.1: the receiver may turn by up to
    0.1° per revolution, 5°/s, as seen from a transmitter), `max_elevation_deg` (40)."""

    name = "rlat-can"
    declared_options = (
        Option("node_id", int, 1, "CAN node id of the receiver", in_range(1, 127)),
        Option("targets", list, REQUIRED, "target id of each photodiode, in diode order", non_empty),
        Option("sigma_t_s", float, 30e-9, "σ of one edge time, s", positive),
        Option("period_tol_s", float, 20e-6, "tolerance when identifying a transmitter by its period", positive),
        Option("lock_deg", float, 0.5, "angle tolerance for locking onto a transmitter", positive),
        Option("track_deg", float, 0.1, "angle tolerance while tracking", positive),
        Option("max_elevation_deg", float, 40.0, "largest elevation the fan geometry accepts", in_range(0.0, 90.0)),
    )
    clock_tick_s = 1.0  # t_device: the node clock in seconds, unwrapped by the driver
    clock_fed_by_driver = True  # fed at each pulse frame: an observation comes up to a revolution later

    def __init__(self, device, site, link) -> None:
        super().__init__(device, site, link)
        o = self.opt
        self.node = o["node_id"]
        self.targets = list(o["targets"])
        # per-edge timing σ: the receiver's jitter plus the 24 MHz timestamp quantisation (tick²/12)
        self.sigma_t = math.sqrt(o["sigma_t_s"] ** 2 + TICK_S**2 / 12.0)
        self.tol = o["period_tol_s"]
        self.track_tol = max(20 * self.sigma_t, 0.5e-6)
        self.lock_rad = math.radians(o["lock_deg"])
        self.track_rad = math.radians(o["track_deg"])
        self.max_el = math.radians(o["max_elevation_deg"])
        self.tx = {s.id: Transmitter.from_params(s.params["rlat"]) for s in site.sensors.values() if "rlat" in s.params}
        if not self.tx:
            raise ValueError(f"site {site.name!r}: no sensor with an `rlat` table for device {device.id!r}")
        self.tracks: dict[tuple[int, str], _Track] = {}
        self.strobes: dict[int, list[float]] = {}
        self._wrap = 0
        self._last_ticks: int | None = None
        self._offset_ns: int | None = None
        self._seq_expected: int | None = None

    # --- time -------------------------------------------------------------------------------
    def _node_time(self, ticks: int) -> float:
        if self._last_ticks is not None and ticks < self._last_ticks - WRAP // 2:
            self._wrap += WRAP
        self._last_ticks = ticks
        return (ticks + self._wrap) * TICK_S

    # --- frames -----------------------------------------------------------------------------
    def handle(self, msg: can.Message, t_ns: int) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        if cid == 0x300 + self.node:
            ev = decode_pulse(data)
            if self._seq_expected is not None and ev.seq != self._seq_expected:
                self.link.count("lost_events", (ev.seq - self._seq_expected) % 16)
            self._seq_expected = (ev.seq + 1) % 16
            t = self._node_time(ev.ticks)
            # node clock → host time: the smallest host-minus-node difference seen (latency floor)
            off = t_ns - int(t * 1e9)
            self.clock_sample(t, t_ns)
            self._offset_ns = off if self._offset_ns is None else min(self._offset_ns, off)
            if ev.diode >= len(self.targets):
                self.link.count("unknown_diode")
                return
            if ev.kind == KIND_STROBE:
                self._strobe(ev.diode, t)
            else:
                self._fan(ev.diode, t)
        elif cid == 0x080 + self.node:
            if len(data) < 3:
                raise ValueError("short error frame")
            self.link.count("node_errors")
            self.link.diag("node_error", device=self.device.id, code=int.from_bytes(data[:2], "little"), diode=data[2])
        elif cid == 0x700 + self.node and len(data) < 1:
            raise ValueError("empty heartbeat")

    def _strobe(self, diode: int, t: float) -> None:
        """Give the strobe to the transmitter whose tracked phase predicts it (up to 3 missed
        revolutions); a transmitter not yet tracked claims it if a strobe came one nominal period
        earlier. The smallest residual wins, so a coincidence with another unit cannot steal it."""
        self._decide_at(diode, t)
        recent = [s for s in self.strobes.get(diode, []) if t - s < 0.1]
        best, owner, revs = self.tol, None, 1
        for sid, tx in self.tx.items():
            tr = self.tracks.get((diode, sid))
            fresh = tr is not None and tr.period > 0 and t - tr.t_strobe < 3.5 * tr.period
            if tr is not None and fresh:
                n = max(1, round((t - tr.t_strobe) / tr.period))
                r = abs(t - tr.t_strobe - n * tr.period)
                # a tracked unit's strobe is predicted to within its jitter: a tight window keeps
                # another unit's strobe (0.6 % of revolutions fall within 20 µs) from being taken
                if r < min(best, self.track_tol):
                    best, owner, revs = r, sid, n
            else:  # never seen, or lost (occlusion, a pulled cable): acquire
                for s in recent:
                    r = abs((t - s) - 1.0 / tx.rev_hz)
                    if r < best:
                        best, owner, revs = r, sid, 0
        recent.append(t)
        self.strobes[diode] = recent
        if owner is None:
            return
        nominal = 1.0 / self.tx[owner].rev_hz
        tr = self.tracks.setdefault((diode, owner), _Track(t_strobe=t, period=nominal))
        if revs == 0:  # (re)acquired: start from the nominal period, unlocked
            tr.period, tr.lock, tr.candidates = nominal, None, []
        elif revs == 1:
            tr.period = 0.9 * tr.period + 0.1 * (t - tr.t_strobe)
            self._end_revolution(diode, owner, tr)
        else:
            self.link.count("missed_strobes", revs - 1)
        tr.t_strobe = t
        tr.pulses = []
        tr.published = False
        tr.decide_psi = self._decide_psi(tr.lock)

    def _fan(self, diode: int, t: float) -> None:
        for sid in self.tx:
            tr = self.tracks.get((diode, sid))
            if tr is None:
                continue
            dt = t - tr.t_strobe
            if 0 <= dt < tr.period:
                psi = 2 * math.pi * dt / tr.period
                tr.pulses.append((psi, t))
                if psi >= tr.decide_psi:
                    self._publish_decided(diode, sid, tr)

    def _decide_at(self, diode: int, t: float) -> None:
        """A strobe of any transmitter at `t` also says how far every locked head on this diode
        has turned: revolutions whose fans are decided by now go out without waiting for a pulse."""
        for sid in self.tx:
            tr = self.tracks.get((diode, sid))
            if (
                tr is not None
                and 0 <= t - tr.t_strobe < tr.period
                and 2 * math.pi * (t - tr.t_strobe) / tr.period >= tr.decide_psi
            ):
                self._publish_decided(diode, sid, tr)

    def _locked_hits(self, tr: _Track):
        """The pulses of this revolution nearest to the locked ψ of each fan, within `track_deg`."""
        lock = tr.lock
        assert lock is not None  # only a locked track has hits
        found = [min(tr.pulses, key=lambda p: _dpsi(p[0], want), default=None) for want in lock]
        return [h for h, want in zip(found, lock, strict=True) if h is not None and _dpsi(h[0], want) < self.track_rad]

    def _decide_psi(self, lock: tuple[float, float] | None) -> float:
        """Where a revolution's fans are decided: once the head has passed both locked ψ, no later
        pulse can be nearer to either, so the hits are those the end of the revolution would take.
        Waiting for the next strobe instead held every observation for the rest of the revolution
        (15.5 ms median at 50 Hz in workshop-full; they now arrive 7–9 ms sooner, docs/performance.md).
        A window that reaches past 0 or 2π (a pulse at the revolution's far end may be nearest) is
        decided by the strobe (inf), as is an unlocked track."""
        if lock is None or not all(self.track_rad <= want <= 2 * math.pi - self.track_rad for want in lock):
            return math.inf
        return max(lock)

    def _publish_decided(self, diode: int, sid: str, tr: _Track) -> None:
        """A locked revolution whose fans are decided: its observation now, with the period tracked
        up to its strobe (the end of the revolution would add a tenth of this one's measured period).
        A miss or an invalid pair is left to the strobe, which counts it."""
        tr.decide_psi = math.inf  # decided once
        hits = self._locked_hits(tr)
        if len(hits) != 2 or hits[0] is hits[1]:
            return
        ang, cov, ok = self._angles(sid, tr, hits[0], hits[1])
        if ok:
            tr.lock, tr.misses, tr.published = (hits[0][0], hits[1][0]), 0, True
            self._publish(diode, sid, tr, hits, ang, cov)

    def _angles(self, sid: str, tr: _Track, p1, p2):
        tx = self.tx[sid]
        model = Transmitter(1.0 / tr.period, tx.tilt, tx.gamma, tx.fan_extent)
        ang, cov, valid = model.angles(tr.t_strobe, p1[1], p2[1], sigma_t=self.sigma_t)
        ok = bool(valid) and abs(float(ang[1])) <= self.max_el
        return ang, cov, ok

    def _end_revolution(self, diode: int, sid: str, tr: _Track) -> None:
        """The revolution between the last two strobes of `sid` is complete: associate its fans
        (a locked revolution whose observation went out as its fans were decided is done)."""
        if tr.published:
            return
        pulses = tr.pulses
        if tr.lock is not None:
            hits = self._locked_hits(tr)
            if len(hits) == 2 and hits[0] is not hits[1]:
                ang, cov, ok = self._angles(sid, tr, hits[0], hits[1])
                if ok:
                    tr.lock, tr.misses = (hits[0][0], hits[1][0]), 0
                    self._publish(diode, sid, tr, hits, ang, cov)
                    return
            tr.misses += 1
            self.link.count("missed_revolutions")
            if tr.misses >= 3:
                tr.lock, tr.candidates = None, []
                self.link.diag("lock_lost", device=self.device.id, transmitter=sid, diode=diode)
            return
        # not locked: ordered pairs that the model accepts (one vectorised call), matched against
        # the last revolution's pairs
        idx = [(i, j) for i in range(len(pulses)) for j in range(len(pulses)) if i != j]
        new = []
        if idx:
            tx = self.tx[sid]
            model = Transmitter(1.0 / tr.period, tx.tilt, tx.gamma, tx.fan_extent)
            t1 = np.array([pulses[i][1] for i, _ in idx])
            t2 = np.array([pulses[j][1] for _, j in idx])
            ang, _, valid = model.angles(tr.t_strobe, t1, t2)
            ok = valid & (np.abs(ang[:, 1]) <= self.max_el)
            for (i, j), good in zip(idx, ok, strict=True):
                if not good:
                    continue
                a, b = pulses[i], pulses[j]
                count = 1 + max(
                    (
                        c
                        for pa, pb, c in tr.candidates
                        if _dpsi(pa, a[0]) < self.lock_rad and _dpsi(pb, b[0]) < self.lock_rad
                    ),
                    default=0,
                )
                new.append((a[0], b[0], count))
        tr.candidates = new
        best = max(new, key=lambda c: c[2], default=None)
        if best is not None and best[2] >= 3 and sum(1 for c in new if c[2] >= 3) == 1:
            tr.lock, tr.candidates, tr.misses = (best[0], best[1]), [], 0
            self.link.diag("locked", device=self.device.id, transmitter=sid, diode=diode, period_s=tr.period)

    def _publish(self, diode, sid, tr, hits, ang, cov) -> None:
        t_mid = 0.5 * (hits[0][1] + hits[1][1])
        t_ns = int(t_mid * 1e9) + (self._offset_ns or 0)
        self.link.observation(
            Observation(
                self.site.name,
                sid,
                self.targets[diode],
                t_ns,
                UNSTAMPED,
                "angles",
                {"theta": float(ang[0]), "phi": float(ang[1])},
                np.asarray(cov, float),
                {
                    "t_strobe_s": tr.t_strobe,
                    "t_fan1_s": hits[0][1],
                    "t_fan2_s": hits[1][1],
                    "period_s": tr.period,
                    "diode": diode,
                    "device": self.device.id,
                },
                t_device=t_mid,
                t_host_ns=t_ns,
            )
        )
