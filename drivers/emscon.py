"""Leica emScon laser-tracker server over TCP: little-endian binary packets (anchors.md §4.4).

Every packet starts with PacketHeaderT {int32 lPacketSize; uint32 type (ES_DataType)}. Commands
(type 0) carry a uint32 ES_Command; answers echo it with a uint32 ES_ResultStatus. Measurements
arrive as SingleMeasResultT (type 2): ReturnDataT {header, status}, measMode, bIsTryMode,
dVal1..3, dStd1..3, dStdTotal, dPointingError1..3, dAprioriStd1..3, dAprioriStdTotal, dTemperature,
dPressure, dHumidity. Unsolicited packets (type 8, SystemStatusChange) arrive interleaved.

Confirmed (anchors.md §4.4, CESAPI): the header, the type values 0/1/2/8, ES_C_GetSystemStatus = 1,
ES_C_SetUnits = 5, ES_C_Initialize = 7, ES_C_StartMeasurement = 49, ES_CS_SCC = 7, result status
0 AllOK / 1 ServerBusy / 2 NotImplemented / 3 WrongParameter / 38 NoTrackerConnected / 39
TrackerNotInitialized. Our assumptions (docs/protocols/emscon.md): ES_C_SetCoordinateSystemType =
10, the SystemUnits and SystemStatus payload layouts, and SCC values = (azimuth counter-clockwise,
zenith angle, distance) in radians and metres.
"""

from __future__ import annotations

import math
import struct
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.base import SENSOR, Driver
from drivers.options import REQUIRED, Option, positive
from drivers.transport import open_serial, read_available
from lvmd.model import UNSTAMPED, Observation

# ES_DataType
DT_COMMAND, DT_ERROR, DT_SINGLE_MEAS, DT_STATUS_CHANGE = 0, 1, 2, 8
# ES_Command
C_GET_SYSTEM_STATUS, C_SET_UNITS, C_INITIALIZE, C_SET_CS_TYPE, C_START_MEASUREMENT = 1, 5, 7, 10, 49
CS_SCC = 7
RS_ALL_OK, RS_SERVER_BUSY = 0, 1

HEADER = struct.Struct("<iI")
COMMAND = struct.Struct("<iII")  # header + command
COMMAND_RESULT = struct.Struct("<iIII")  # header + command + status
SET_UNITS = struct.Struct("<iII5I")  # + len, ang, temp, press, hum unit types
SET_CS = struct.Struct("<iIII")  # + coordinate system type
SYSTEM_STATUS = struct.Struct("<iIII4Ii")  # + processor, laser, adm, weather status, serial
SINGLE_MEAS = struct.Struct("<iIIIi3d3dd3d3dd3d")
STATUS_CHANGE = struct.Struct("<iII")
ERROR = struct.Struct("<iIII")  # header + command + status
MAX_PACKET = 4096
KNOWN_TYPES = {DT_COMMAND, DT_ERROR, DT_SINGLE_MEAS, DT_STATUS_CHANGE}


def command(cmd: int, *payload: int) -> bytes:
    """A client command packet: header, ES_Command, then uint32 parameters."""
    fmt = "<iII" + "I" * len(payload)
    return struct.pack(fmt, struct.calcsize(fmt), DT_COMMAND, cmd, *payload)


@dataclass
class Packet:
    type: int
    data: bytes


class PacketFramer:
    """Cuts packets out of the byte stream by their header. A header with an impossible size or an
    unknown type is garbage: one byte is dropped and the search goes on (resynchronisation).
    The buffer never holds more than one maximal packet plus one read."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.garbage = 0

    def feed(self, data: bytes) -> list[Packet]:
        self._buf += data
        out = []
        while len(self._buf) >= HEADER.size:
            size, typ = HEADER.unpack_from(self._buf)
            if not (HEADER.size <= size <= MAX_PACKET) or typ not in KNOWN_TYPES:
                del self._buf[0]
                self.garbage += 1
                continue
            if len(self._buf) < size:
                break
            out.append(Packet(typ, bytes(self._buf[:size])))
            del self._buf[:size]
        if len(self._buf) > 2 * MAX_PACKET:
            self.garbage += len(self._buf) - MAX_PACKET
            del self._buf[:-MAX_PACKET]
        return out

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def drop_partial(self) -> int:
        """Drop a packet begun and never finished (its sender cut it); the bytes count as garbage."""
        n = len(self._buf)
        self._buf.clear()
        self.garbage += n
        return n


class EmsconError(ValueError):
    pass


@dataclass
class SingleMeas:
    status: int
    meas_mode: int
    try_mode: int
    val: tuple[float, float, float]
    std: tuple[float, float, float]
    std_total: float
    pointing: tuple[float, float, float]
    apriori: tuple[float, float, float]
    apriori_total: float
    meteo: tuple[float, float, float]


def parse_single_meas(p: Packet) -> SingleMeas:
    if p.type != DT_SINGLE_MEAS or len(p.data) != SINGLE_MEAS.size:
        raise EmsconError(f"SingleMeasResult of {len(p.data)} bytes, expected {SINGLE_MEAS.size}")
    f = SINGLE_MEAS.unpack(p.data)
    m = SingleMeas(f[2], f[3], f[4], f[5:8], f[8:11], f[11], f[12:15], f[15:18], f[18], f[19:22])
    if not all(math.isfinite(v) for v in (*m.val, *m.std, *m.meteo)):
        raise EmsconError("non-finite value")
    # physical sanity: emScon packets carry no checksum, and a truncated packet followed by the next
    # one frames as a full-size result made of two halves (seen at 1 kHz under load: σ = 9e-228,
    # p = 1.6e40): a tracker's range, σ between 1 nm/nrad and 1 m/rad, air at −40…70 °C,
    # 500…1200 hPa, 0…100 % RH
    if not (0.0 < m.val[2] < 1e4 and abs(m.val[0]) <= 4 * math.pi and -0.1 <= m.val[1] <= math.pi + 0.1):
        raise EmsconError(f"values out of range: {m.val}")
    if not all(1e-9 <= v < 1.0 for v in m.std):
        raise EmsconError(f"standard deviations out of range: {m.std}")
    T, P, H = m.meteo
    if not (-40.0 <= T <= 70.0 and 500.0 <= P <= 1200.0 and 0.0 <= H <= 100.0):
        raise EmsconError(f"implausible air state: T={T:.6g} P={P:.6g} H={H:.6g}")
    return m


def parse_command_result(p: Packet) -> tuple[int, int]:
    """(command, status) of an answer or an error packet."""
    if len(p.data) < COMMAND_RESULT.size:
        raise EmsconError(f"answer of {len(p.data)} bytes")
    _, _, cmd, status = COMMAND_RESULT.unpack_from(p.data)
    return cmd, status


class EmsconDriver(Driver):
    """Initialises the tracker (Initialize, SetUnits SI, SetCoordinateSystemType SCC), then asks for
    one StartMeasurement per cycle and turns each SingleMeasResult into a hybrid observation with
    the tracker's own standard deviations. Options: `sensor`, `target`, `rate_hz` (10),
    `timeout_s` (1.0)."""

    name = "emscon"
    declared_options = (
        SENSOR,
        Option("target", str, REQUIRED, "the reflector's target id"),
        Option("rate_hz", float, 10.0, "measurement rate asked of the tracker", positive),
        Option("timeout_s", float, 1.0, "reply timeout", positive),
        Option("status_every_s", float, 5.0, "period of the tracker status query", positive),
    )
    MAX_TIMEOUTS = 3
    #: A packet begun and unfinished this long was cut (a tracker writes each packet whole; the
    #: check runs after each empty read, i.e. within the port's 50 ms time-out)
    CUT_AFTER_S = 0.02

    def __init__(self, device, site, link) -> None:
        super().__init__(device, site, link)
        o = self.opt
        self.sensor = self.sensor_option()
        self.target = o["target"]
        self.period = 1.0 / o["rate_hz"]
        self.timeout = o["timeout_s"]
        self.status_every_s = o["status_every_s"]
        self._status: dict[str, Any] | None = None

    def handle(self, p: Packet, t_ns: int) -> tuple[str, Any]:
        """Classify one packet: ('answer', (cmd, status)), ('meas', SingleMeas), ('status', code)
        or ('error', (cmd, status)); malformed packets are counted and reported as ('bad', msg)."""
        try:
            if p.type == DT_SINGLE_MEAS:
                return "meas", parse_single_meas(p)
            if p.type == DT_STATUS_CHANGE:
                if len(p.data) < STATUS_CHANGE.size:
                    raise EmsconError("short SystemStatusChange")
                return "status", STATUS_CHANGE.unpack_from(p.data)[2]
            kind = "error" if p.type == DT_ERROR else "answer"
            return kind, parse_command_result(p)
        except EmsconError as e:
            self.link.count("parse_errors")
            self.link.diag("bad_packet", device=self.device.id, error=str(e), type=p.type)
            return "bad", str(e)

    def observation(self, m: SingleMeas, t_ns: int) -> Observation:
        az, zen, d = m.val
        s_az, s_zen, s_d = m.std
        flags = [] if m.status == RS_ALL_OK else [f"status:{m.status}"]
        if m.try_mode:
            flags.append("try_mode")
        raw = {
            "emscon": {
                "dVal1": az,
                "dVal2": zen,
                "dVal3": d,
                "dStd1": s_az,
                "dStd2": s_zen,
                "dStd3": s_d,
                "measMode": m.meas_mode,
                "status": m.status,
                "dTemperature": m.meteo[0],
                "dPressure": m.meteo[1],
                "dHumidity": m.meteo[2],
            },
            "device": self.device.id,
        }
        # SCC: dVal1 azimuth (counter-clockwise), dVal2 zenith, dVal3 distance; std in the same order
        return Observation(
            self.site.name,
            self.sensor.id,
            self.target,
            t_ns,
            UNSTAMPED,
            "hybrid",
            {"d": d, "theta": math.remainder(az, 2 * math.pi), "phi": math.pi / 2 - zen},
            np.diag([s_d**2, s_az**2, s_zen**2]),
            raw,
            t_host_ns=t_ns,
            flags=flags,
        )

    def _await(self, port, framer: PacketFramer, want: str, cmd: int | None = None):
        """Read until a packet of kind `want` (and command `cmd`) arrives; interleaved unsolicited
        packets are handled on the way. None on time-out, or as soon as a packet has been cut: a
        packet begun and left unfinished for `CUT_AFTER_S` is dropped (counted `cut_packets`),
        since the answer it held will not come. (Waiting out `timeout_s` instead cost 0.5 s per
        cut packet: at 1 kHz with the simulator's realistic faults, ≈ 70 measurements a second
        got through.)"""
        deadline = self.io.monotonic() + self.timeout
        last_rx = self.io.monotonic()
        while self.io.monotonic() < deadline:
            data = read_available(port)
            if not data:
                if framer.buffered and self.io.monotonic() - last_rx > self.CUT_AFTER_S:
                    self.link.count("garbage", framer.drop_partial())
                    self.link.count("cut_packets")
                    return None
                continue
            last_rx = self.io.monotonic()
            before = framer.garbage
            for p in framer.feed(data):
                kind, val = self.handle(p, self.io.now_ns())
                if kind == "status":
                    self.link.diag("tracker_status", device=self.device.id, code=val)
                elif kind == "error":
                    self.link.count("error_packets")
                    self.link.diag("tracker_error", device=self.device.id, command=val[0], status=val[1])
                    if cmd is not None and val[0] == cmd:
                        return kind, val
                elif kind == want and (cmd is None or kind != "answer" or val[0] == cmd):
                    return kind, val
            if framer.garbage > before:
                self.link.count("garbage", framer.garbage - before)
        self.link.count("timeouts")
        return None

    def _command(self, port, framer, pkt: bytes, cmd: int) -> int | None:
        port.write(pkt)
        r = self._await(port, framer, "answer", cmd)
        return None if r is None else r[1][1]

    def system_status(self, port, framer) -> None:
        """ES_C_GetSystemStatus; a change of the status words is a diag event."""
        port.write(command(C_GET_SYSTEM_STATUS))
        deadline = self.io.monotonic() + self.timeout
        while self.io.monotonic() < deadline:
            data = read_available(port)
            for p in framer.feed(data) if data else []:
                if p.type == DT_COMMAND and len(p.data) == SYSTEM_STATUS.size:
                    f = SYSTEM_STATUS.unpack(p.data)
                    status = {
                        "result": f[3],
                        "processor": f[4],
                        "laser": f[5],
                        "adm": f[6],
                        "weather": f[7],
                        "serial": f[8],
                    }
                    if status != self._status:
                        self._status = status
                        self.link.diag("tracker_system_status", device=self.device.id, **status)
                    return
                self.handle(p, self.io.now_ns())
        self.link.count("timeouts")

    def initialise(self, port, framer) -> str | None:
        """None when the tracker is ready, else the reason."""
        for pkt, cmd in (
            (command(C_INITIALIZE), C_INITIALIZE),
            (command(C_SET_UNITS, 0, 0, 0, 0, 0), C_SET_UNITS),
            (command(C_SET_CS_TYPE, CS_SCC), C_SET_CS_TYPE),
        ):
            status = self._command(port, framer, pkt, cmd)
            if status != RS_ALL_OK:
                return f"command {cmd} answered {status}"
        return None

    def open(self):
        return self.io.open("serial", open_serial, self.device.transport, timeout=0.05)

    def session(self, port, stop: threading.Event) -> str:
        framer = PacketFramer()
        why = self.initialise(port, framer)
        if why is not None:
            return f"initialisation failed: {why}"
        self.link.connected(True)
        misses = 0
        next_t = next_status = self.io.monotonic()
        while not stop.is_set():
            if self.io.monotonic() >= next_status:
                self.system_status(port, framer)
                next_status += self.status_every_s
            t_ns = self.io.now_ns()
            port.write(command(C_START_MEASUREMENT))
            r = self._await(port, framer, "meas", C_START_MEASUREMENT)
            if r is None:
                misses += 1
                if misses >= self.MAX_TIMEOUTS:
                    return f"{misses} consecutive time-outs"
            else:
                misses = 0
                if r[0] == "meas":
                    self.link.observation(self.observation(r[1], t_ns))
                elif r[1][1] == RS_SERVER_BUSY:
                    self.link.count("busy")
            next_t += self.period
            self.io.wait(stop, max(0.0, next_t - self.io.monotonic()))
        return "stopped"
