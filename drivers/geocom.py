"""Leica GeoCOM (total stations / TS, MS, TM30/50, Nova) over serial or TCP (anchors.md §4.3).

ASCII, lines ending CR LF. Request `%R1Q,<RPC>[,<TrId>[,<CRC16>]]:<p1>,<p2>,…`, reply
`%R1P,<COM_RC>,<TrId>[,<CRC16>]:<RC>[,<v1>,…]`. COM_RC is the communication layer's code, RC the
procedure's. Transaction ids (0…32767) are echoed, which is how a late reply after a time-out is
recognised and discarded (GeoComPy #55). Angles in radians, distances in metres.

RPCs used: 0 COM_NullProc (ping), 2008 TMC_DoMeasure(Command, Inclination), 2108
TMC_GetSimpleMea(WaitTime, Inclination) → Hz, V, SlopeDistance, 2082 TMC_GetCoordinate →
E, N, H, …, 2167 TMC_GetFullMeas. Return codes 1283 (no full correction) and 1284 (accuracy not
guaranteed) carry valid data: kept, with a `warning:<rc>` flag; 1285 means angles without a
distance: an `angles` observation.

Our assumptions (not confirmed from a Leica document, see docs/protocols/geocom.md): the CRC is
CRC-16/ARC of the line without its CRC field, written in decimal; the 2167 reply order is
Hz, V, AccAngle, CrossIncl, LengthIncl, AccIncl, SlopeDist, DistTime.

Angles: Hz is the horizontal circle reading, clockwise seen from above; V the zenith angle. In the
instrument's local frame (x at Hz = 0, z up) DESIGN.md §4's azimuth is θ = −Hz and the elevation
φ = π/2 − V.
"""

from __future__ import annotations

import math
import re
import threading
from dataclasses import dataclass

import numpy as np

from drivers.base import SENSOR, Driver
from drivers.cricket import LineFramer
from drivers.options import REQUIRED, Option, in_range, positive
from drivers.transport import open_serial, read_available
from lvmd.model import UNSTAMPED, Observation

RC_OK = 0
WARNINGS = {1283: "no_full_correction", 1284: "accuracy_not_guaranteed"}
RC_ANGLE_OK = 1285
RC_BUSY = 1293
MAX_TRID = 32767
_REPLY = re.compile(r"^%R1P,(\d+),(\d+)(?:,(\d+))?:(\d+)(?:,(.*))?$")


def crc16_arc(data: bytes) -> int:
    """CRC-16/ARC (poly 0x8005 reflected, init 0, no final xor)."""
    crc = 0
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v + '"'
    return str(int(v))


def format_request(rpc: int, trid: int | None = None, params=(), crc: bool = False) -> bytes:
    """`%R1Q,<RPC>[,<TrId>[,<CRC>]]:<params>\\r\\n`."""
    head = f"%R1Q,{rpc}" if trid is None else f"%R1Q,{rpc},{trid}"
    body = ",".join(_fmt(p) for p in params)
    if crc:
        if trid is None:
            raise ValueError("a CRC needs a transaction id")
        head += f",{crc16_arc((head + ':' + body).encode('ascii'))}"
    return (head + ":" + body + "\r\n").encode("ascii")


class GeoComError(ValueError):
    pass


@dataclass
class Reply:
    com_rc: int
    trid: int
    rc: int
    values: list[str]
    crc: int | None = None

    def floats(self, n: int) -> list[float]:
        if len(self.values) < n:
            raise GeoComError(f"reply has {len(self.values)} values, expected {n}")
        try:
            out = [float(v) for v in self.values[:n]]
        except ValueError:
            raise GeoComError(f"non-numeric value in {self.values[:n]}") from None
        if not all(math.isfinite(v) for v in out):
            raise GeoComError("non-finite value")
        return out


def parse_reply(line: bytes) -> Reply:
    """Parse one reply line; checks the CRC when the reply carries one."""
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        raise GeoComError("non-ASCII bytes") from None
    m = _REPLY.match(text)
    if not m:
        raise GeoComError(f"not a GeoCOM reply: {text[:60]!r}")
    com_rc, trid, crc, rc, rest = m.groups()
    values = [v.strip().strip('"') for v in rest.split(",")] if rest else []
    if crc is not None:
        head = f"%R1P,{com_rc},{trid}"
        body = text[text.index(":") + 1 :]
        if crc16_arc((head + ":" + body).encode("ascii")) != int(crc):
            raise GeoComError("CRC mismatch")
    return Reply(int(com_rc), int(trid), int(rc), values, int(crc) if crc else None)


def hz_v_to_angles(hz: float, v: float) -> tuple[float, float]:
    """(θ, φ) of DESIGN.md §4 from the horizontal circle reading and the zenith angle."""
    theta = math.remainder(-hz, 2 * math.pi)
    return theta, math.pi / 2 - v


class GeoComDriver(Driver):
    """Polls a GeoCOM instrument: DoMeasure then GetSimpleMea (or GetFullMeas), one observation
    per cycle. Options (site `[[device]]`): `sensor`, `target`, `rate_hz` (10), `timeout_s` (1.0),
    `crc` (false), `program` (TMC_MEASURE_PRG, 1 DISTANCE), `full` (use 2167), `baudrate`."""

    name = "geocom"
    declared_options = (
        SENSOR,
        Option("target", str, REQUIRED, "the reflector's target id"),
        Option("rate_hz", float, 10.0, "measurement rate", positive),
        Option("timeout_s", float, 1.0, "reply timeout", positive),
        Option("crc", bool, False, "append and check the CRC-16 of each request and reply"),
        Option("program", int, 1, "TMC measurement program (1: TMC_DEF_DIST)", in_range(0, 10)),
        Option("full", bool, False, "use TMC_GetFullMeas (angles, distance and their accuracies)"),
        Option("baudrate", int, 115200, "serial speed", positive),
        Option("coordinates_every", int, 10, "cycles between TMC_GetCoordinate cross-checks", positive),
    )
    MAX_TIMEOUTS = 3
    #: After a line that failed to parse (a bad CRC, a cut line), the request is over once the port
    #: has been quiet this long (at least one empty read, ≤ the port's 50 ms time-out): its answer
    #: was that line, and no other comes. Waiting out `timeout_s` instead cost 0.5–1 s per
    #: corrupted reply (docs/protocols/geocom.md).
    BAD_REPLY_QUIET_S = 0.02

    def __init__(self, device, site, link) -> None:
        super().__init__(device, site, link)
        o = self.opt
        self.sensor = self.sensor_option()
        self.target = o["target"]
        self.period = 1.0 / o["rate_hz"]
        self.timeout = o["timeout_s"]
        self.crc = o["crc"]
        self.program = o["program"]
        self.full = o["full"]
        self.baudrate = o["baudrate"]
        self._trid = 0
        self.cycle = 0
        self.coords_every = o["coordinates_every"]
        self._coords: list[float] | None = None

    # --- transactions -----------------------------------------------------------------------
    def _next_trid(self) -> int:
        self._trid = self._trid % MAX_TRID + 1
        return self._trid

    def call(self, port, framer: LineFramer, rpc: int, params=()) -> Reply | None:
        """Send one request and wait for the reply with the same transaction id. Replies with
        another id (late answers to timed-out requests) are counted and discarded. None on
        time-out, or once the port is quiet `BAD_REPLY_QUIET_S` after a line that did not parse
        (counted `bad_replies`): the instrument answers each request once, so that was the answer."""
        trid = self._next_trid()
        port.write(format_request(rpc, trid, params, self.crc))
        deadline = self.io.monotonic() + self.timeout
        bad_at: float | None = None  # when a line that failed to parse came
        while self.io.monotonic() < deadline:
            data = read_available(port)
            if not data:
                if bad_at is not None and self.io.monotonic() - bad_at >= self.BAD_REPLY_QUIET_S:
                    self.link.count("bad_replies")
                    return None
                continue
            for line in framer.feed(data):
                self.link.count("lines")
                try:
                    reply = parse_reply(line)
                except GeoComError as e:
                    self.link.count("parse_errors")
                    self.link.diag("bad_line", device=self.device.id, error=str(e))
                    bad_at = self.io.monotonic()
                    continue
                if reply.trid != trid:
                    self.link.count("late_replies")
                    continue
                return reply
        self.link.count("timeouts")
        self.link.diag("timeout", device=self.device.id, rpc=rpc, timeout_s=self.timeout)
        return None

    # --- conversion -------------------------------------------------------------------------
    def observation(self, reply: Reply, rpc: int, t_ns: int) -> Observation | None:
        """Reply of 2108/2167 → hybrid (or angles, RC 1285) observation in the sensor's frame."""
        try:
            if rpc == 2167:
                hz, v, acc_ang, _, _, _, sd, _ = reply.floats(8)
            else:
                hz, v, sd = reply.floats(3)
                acc_ang = None
        except GeoComError as e:
            self.link.count("short_replies")
            self.link.diag("short_reply", device=self.device.id, rpc=rpc, rc=reply.rc, error=str(e))
            return None
        theta, phi = hz_v_to_angles(hz, v)
        sig = self.sensor.sigma
        s_th = acc_ang if acc_ang and acc_ang > 0 else sig.theta
        s_ph = acc_ang if acc_ang and acc_ang > 0 else sig.phi
        flags = [f"warning:{reply.rc}"] if reply.rc in WARNINGS else []
        raw = {"rpc": rpc, "rc": reply.rc, "Hz": hz, "V": v, "SlopeDistance": sd, "device": self.device.id}
        if self._coords is not None:  # the instrument's own E, N, H (2082), when last asked for
            raw["ENH"], self._coords = self._coords, None
        if reply.rc == RC_ANGLE_OK or sd <= 0:
            return Observation(
                self.site.name,
                self.sensor.id,
                self.target,
                t_ns,
                UNSTAMPED,
                "angles",
                {"theta": theta, "phi": phi},
                np.diag([s_th**2, s_ph**2]),
                raw,
                t_host_ns=t_ns,
                flags=[*flags, "no_distance"],
            )
        s_d = float(sig.distance(sd))
        return Observation(
            self.site.name,
            self.sensor.id,
            self.target,
            t_ns,
            UNSTAMPED,
            "hybrid",
            {"d": sd, "theta": theta, "phi": phi},
            np.diag([s_d**2, s_th**2, s_ph**2]),
            raw,
            t_host_ns=t_ns,
            flags=flags,
        )

    def measure_once(self, port, framer: LineFramer) -> bool:
        """One measurement cycle; False when the instrument did not answer."""
        r = self.call(port, framer, 2008, (self.program, 1))
        if r is None:
            return False
        self.cycle += 1
        if self.coords_every and self.cycle % self.coords_every == 0:
            c = self.call(port, framer, 2082, (int(self.timeout * 500), 1))
            if c is not None and c.rc in (RC_OK, *WARNINGS):
                try:
                    self._coords = c.floats(3)
                except GeoComError:
                    self.link.count("short_replies")
        rpc, params = (2167, (int(self.timeout * 500), 1)) if self.full else (2108, (int(self.timeout * 500), 1))
        t_ns = self.io.now_ns()
        r = self.call(port, framer, rpc, params)
        if r is None:
            return False
        if r.com_rc != 0:
            self.link.count("com_errors")
            self.link.diag("com_error", device=self.device.id, rpc=rpc, com_rc=r.com_rc)
        elif r.rc in (RC_OK, RC_ANGLE_OK) or r.rc in WARNINGS:
            obs = self.observation(r, rpc, t_ns)
            if obs is not None:
                self.link.observation(obs)
        elif r.rc == RC_BUSY:
            self.link.count("busy")
        else:
            self.link.count(f"rc:{r.rc}")
            self.link.diag("return_code", device=self.device.id, rpc=rpc, rc=r.rc)
        return True

    def open(self):
        return self.io.open(
            "serial",
            open_serial,
            self.device.transport,
            timeout=0.05,
            baudrate=self.baudrate,
            bytesize=8,
            parity="N",
            stopbits=1,
        )

    def session(self, port, stop: threading.Event) -> str:
        framer = LineFramer(max_line=1024)
        port.write(b"\n")  # flush the instrument's input buffer
        if self.call(port, framer, 0) is None:
            return "no answer to COM_NullProc"
        self.link.connected(True)
        misses = 0
        next_t = self.io.monotonic()
        while not stop.is_set():
            misses = 0 if self.measure_once(port, framer) else misses + 1
            if misses >= self.MAX_TIMEOUTS:
                return f"{misses} consecutive time-outs"
            next_t += self.period
            self.io.wait(stop, max(0.0, next_t - self.io.monotonic()))
        return "stopped"
