"""MIT Cricket v2 listener over serial (anchors.md §4.1; Cricket v2 User Manual, MIT CSAIL 2005).

Link: ASCII, 115200 bit/s, 8N1, Xon/Xoff. One line per beacon heard; output format 3 (default)
    VR=2.0,ID=1:5e:3c:3c:a:0:0:ba,SP=MIT-0,DB=14,DR=423,TM=1045,TS=207040
and the legacy formats of the `OU` command
    $Cricket2,ver=3.0,id=45,dist=17,duration=1435,time=1195          (OU 1)
    $Cricket2,ver=3.0,space=MIT-0,id=45,dist=11,duration=1435        (OU 2)
`G CF` answers with a "Cricket configuration:" report of `Name: value` lines.

Meaning: DR is the ultrasonic time of flight in µs, already compensated by the unit's timer offset;
the manual recommends it over DB. DB is the unit's own distance (cm in metric). TS is the listener's
system time (kept as the device clock); TM is kept raw, its meaning is unverified.

Roles (DESIGN.md §5): the network sensor is the ceiling *beacon* (its site `ultrasound.beacon_id`
names the `ID` it sends), the target is the listener on the probe (this device's `target`).
"""

from __future__ import annotations

import math
import re
import threading
from dataclasses import dataclass, field
from typing import Any, Literal, overload

import numpy as np

from drivers.base import Driver
from drivers.options import REQUIRED, Option, in_range
from drivers.transport import open_serial, read_available
from lvmd.model import UNSTAMPED, Observation

SERIAL_SETTINGS = {"baudrate": 115200, "bytesize": 8, "parity": "N", "stopbits": 1, "xonxoff": True}
MAX_LINE = 256  # longest line accepted; longer runs are garbage (format 3 lines are < 90 B)
MAX_TOF_US = 100_000  # 34 m of flight: anything longer is not an ultrasound range
DEFAULT_T_C = 20.0


def speed_of_sound(T_C: float) -> float:
    """Speed of sound in dry air, c(T) = 331.3 m/s · √(1 + T/273.15 K).

    The ideal-gas relation c = √(γ R T / M) scaled to its 0 °C value 331.3 m/s (e.g. Kinsler et al.,
    *Fundamentals of Acoustics*, 4th ed., eq. 5.6.8). The book gives no s(T) (book_ch1-3 §4.2.2);
    it quotes ≈340 m/s at 20 °C (rounded) and 343 m/s at 21 °C; this gives 343.2 and 343.8.
    Humidity is neglected, as the book allows for ΔRH ≤ 30–40 % (book §7.2)."""
    return 331.3 * math.sqrt(1.0 + T_C / 273.15)


SPEED_OF_LIGHT = 299_792_458.0


def tdoa_distance(dt_s: float, s_m_s: float, c_m_s: float = SPEED_OF_LIGHT) -> float:
    """d = Δt / (1/s − 1/c), book eq. 3.7 (the RF pulse's own flight time included). The driver
    uses d ≈ s·Δt (eq. 3.8): the difference is 4 µm at 3.4 m (book_ch1-3 B5), far below σ."""
    return dt_s / (1.0 / s_m_s - 1.0 / c_m_s)


class CricketParseError(ValueError):
    pass


@dataclass
class CricketReading:
    """One range event as the listener reports it."""

    beacon_id: str
    tof_us: int
    db: int | None = None
    space: str | None = None
    version: str | None = None
    tm: int | None = None
    ts: int | None = None
    fmt: int = 3


@dataclass
class ConfigLine:
    """One `Name: value` line of the `G CF` report."""

    name: str
    value: str


class LineFramer:
    """Cuts lines out of a byte stream; survives garbage, split and merged lines.

    A run longer than MAX_LINE without a newline is discarded up to the next newline (counted in
    `overlong`); the buffer therefore never exceeds MAX_LINE bytes."""

    def __init__(self, max_line: int = MAX_LINE) -> None:
        self.max_line = max_line
        self._buf = bytearray()
        self._skipping = False
        self.overlong = 0

    def feed(self, data: bytes) -> list[bytes]:
        lines: list[bytes] = []
        start = 0
        while True:
            nl = data.find(b"\n", start)
            if nl < 0:
                break
            chunk = data[start:nl]
            if self._skipping:
                self._skipping = False
            elif len(self._buf) + len(chunk) > self.max_line:
                self.overlong += 1
            else:
                self._buf += chunk
                line = bytes(self._buf).strip(b"\r \t\x00")
                if line:
                    lines.append(line)
            self._buf.clear()
            start = nl + 1
        rest = data[start:]
        if not self._skipping:
            if len(self._buf) + len(rest) > self.max_line:
                self.overlong += 1
                self._buf.clear()
                self._skipping = True
            else:
                self._buf += rest
        return lines

    @property
    def buffered(self) -> int:
        return len(self._buf)


_ID_RE = re.compile(r"^[0-9a-fA-F]{1,2}(:[0-9a-fA-F]{1,2}){7}$")


@overload
def _int_field(fields: dict[str, str], key: str, line: str, required: Literal[True] = True) -> int: ...
@overload
def _int_field(fields: dict[str, str], key: str, line: str, required: Literal[False]) -> int | None: ...
def _int_field(fields: dict[str, str], key: str, line: str, required: bool = True) -> int | None:
    v = fields.get(key)
    if v is None:
        if required:
            raise CricketParseError(f"missing {key}= in {line!r}")
        return None
    try:
        return int(v)
    except ValueError:
        raise CricketParseError(f"{key}={v!r} is not an integer") from None


def parse_line(raw: bytes) -> CricketReading | ConfigLine | None:
    """Parse one line. Returns None for lines that carry nothing (echoes, report titles);
    raises CricketParseError for lines that look like data but are malformed."""
    try:
        line = raw.decode("ascii")
    except UnicodeDecodeError:
        raise CricketParseError("non-ASCII bytes") from None
    if not line.isprintable():
        raise CricketParseError("control characters in line")
    if line.startswith("VR=") or ("ID=" in line and "DR=" in line):
        fields = _kv(line, ",", "=")
        beacon = fields.get("ID", "")
        if not _ID_RE.match(beacon):
            raise CricketParseError(f"bad beacon ID {beacon!r}")
        reading = CricketReading(
            beacon_id=beacon.lower(),
            tof_us=_int_field(fields, "DR", line),
            db=_int_field(fields, "DB", line, False),
            space=fields.get("SP"),
            version=fields.get("VR"),
            tm=_int_field(fields, "TM", line, False),
            ts=_int_field(fields, "TS", line, False),
            fmt=3,
        )
    elif line.startswith("$Cricket2,"):
        fields = _kv(line[len("$Cricket2,") :], ",", "=")
        ident = fields.get("id", "")
        if not ident.isdigit():
            raise CricketParseError(f"bad legacy id {ident!r}")
        fmt = 2 if "space" in fields else 1
        reading = CricketReading(
            beacon_id=ident,
            tof_us=_int_field(fields, "duration", line),
            db=_int_field(fields, "dist", line, False),
            space=fields.get("space"),
            version=fields.get("ver"),
            ts=_int_field(fields, "time", line, False),
            fmt=fmt,
        )
    elif ":" in line and not line.startswith(("G ", "P ")):
        name, _, value = line.partition(":")
        if not value.strip():
            return None  # "Cricket configuration:" title
        return ConfigLine(name.strip(), value.split("//")[0].strip())
    else:
        return None  # command echo or an unknown informational line
    if not 0 < reading.tof_us <= MAX_TOF_US:
        raise CricketParseError(f"time of flight {reading.tof_us} µs outside (0, {MAX_TOF_US}]")
    return reading


def _kv(text: str, sep: str, eq: str) -> dict[str, str]:
    out = {}
    for part in text.split(sep):
        k, e, v = part.partition(eq)
        if not e or not k:
            raise CricketParseError(f"field {part!r} is not key{eq}value")
        if k in out:
            raise CricketParseError(f"field {k} repeated (merged lines?)")
        out[k] = v
    return out


@dataclass
class ListenerState:
    """What the driver learned from the `G CF` report."""

    config: dict[str, str] = field(default_factory=dict)

    @property
    def temperature_C(self) -> float | None:
        for k, v in self.config.items():
            if k.lower().startswith("local temperature"):
                try:
                    return float(v)
                except ValueError:
                    return None
        return None


#: A listener's `G CF` dump has about twenty settings; more distinct names than this are garbage.
MAX_CONFIG_KEYS = 64


class CricketConverter:
    """Reading → `lvm.obs/1` distance observation, using the site's beacon table."""

    def __init__(self, site, device, target: str, T_C: float | None = None) -> None:
        self.site = site
        self.device = device
        self.target = target
        self.T_C = T_C  # the device's `T_C` option: the temperature when nothing measures it
        self.beacons: dict[str, Any] = {}
        for s in site.sensors.values():
            us = s.params.get("ultrasound", {})
            if "beacon_id" in us:
                self.beacons[str(us["beacon_id"]).lower()] = s

    def convert(self, r: CricketReading, state: ListenerState, t_host_ns: int) -> Observation | None:
        sensor = self.beacons.get(r.beacon_id)
        if sensor is None:
            return None
        us = sensor.params.get("ultrasound", {})
        flags: list[str] = []
        T = state.temperature_C
        if T is None:
            T = us.get("T_C", self.T_C)
        if T is None:
            T, flags = DEFAULT_T_C, ["assumed_temperature"]
        c = speed_of_sound(float(T))
        offset = float(us.get("offset_us", 0.0))
        d = c * (r.tof_us - offset) * 1e-6
        if d <= 0:
            return None
        sigma = float(sensor.sigma.distance(d))
        return Observation(
            site=self.site.name,
            sensor=sensor.id,
            target=self.target,
            t_ns=t_host_ns,
            seq=UNSTAMPED,
            kind="distance",
            values={"d": d},
            cov=np.array([[sigma * sigma]]),
            raw={
                "tof_us": r.tof_us,
                "T_C": float(T),
                "c_m_s": c,
                "offset_us": offset,
                "beacon_id": r.beacon_id,
                "db": r.db,
                "space": r.space,
                "tm": r.tm,
                "format": r.fmt,
                "listener": self.device.id,
            },
            t_device=r.ts,
            t_host_ns=t_host_ns,
            flags=flags,
        )


class CricketDriver(Driver):
    """Reads a Cricket listener: asks for `G CF` on connect, then turns every range line into an
    observation. Disconnects are reported and the port is reopened every `retry_interval_s`."""

    name = "cricket"
    declared_options = (
        Option("target", str, REQUIRED, "the target (probe listener) id this listener is"),
        Option(
            "T_C",
            float,
            None,
            "air temperature, °C, when neither the listener nor the beacon reports it",
            in_range(-40.0, 80.0),
        ),
    )
    clock_tick_s = 1e-3  # TS: the listener's system time in ms (32-bit)
    clock_wrap = 1 << 32

    def __init__(self, device, site, link) -> None:
        super().__init__(device, site, link)
        self.converter = CricketConverter(site, device, self.opt["target"], self.opt["T_C"])
        self.state = ListenerState()

    def handle_bytes(self, data: bytes, framer: LineFramer, t_host_ns: int) -> None:
        """Frame, parse, convert and publish; never raises on bad input."""
        before = framer.overlong
        for line in framer.feed(data):
            self.link.count("lines")
            try:
                item = parse_line(line)
            except CricketParseError as e:
                self.link.count("parse_errors")
                self.link.diag(
                    "bad_line", device=self.device.id, error=str(e), line=line[:120].decode("ascii", "replace")
                )
                continue
            if isinstance(item, ConfigLine):
                if item.name in self.state.config or len(self.state.config) < MAX_CONFIG_KEYS:
                    self.state.config[item.name] = item.value
                else:  # garbage that parses as config lines must not grow the state
                    self.link.count("config_overflow")
            elif isinstance(item, CricketReading):
                obs = self.converter.convert(item, self.state, t_host_ns)
                if obs is None:
                    self.link.count("unknown_beacon")
                    self.link.diag(
                        "unknown_sensor",
                        device=self.device.id,
                        beacon_id=item.beacon_id,
                        error=f"beacon {item.beacon_id} is not a sensor of site {self.site.name!r}",
                    )
                else:
                    self.link.observation(obs)
        if framer.overlong > before:
            self.link.count("garbage", framer.overlong - before)

    def open(self):
        return self.io.open("serial", open_serial, self.device.transport, **SERIAL_SETTINGS)

    def session(self, port, stop: threading.Event) -> str:
        self.link.connected(True)
        framer = LineFramer()
        port.write(b"G CF\r\n")
        while not stop.is_set():
            data = read_available(port)
            if data:
                self.handle_bytes(data, framer, self.io.now_ns())
        return "stopped"
