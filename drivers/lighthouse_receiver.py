"""One Lighthouse receiver's reports → its sweep angles, as libsurvive decodes them (issue 31
item 2). Sans-I/O: the live driver (pyusb) and a capture's replay feed it the same reports.

A receiver's report is ignored until its configuration has been read (libsurvive does the same:
it cannot number photodiodes without the configuration's channelMap). The IMU report's 32-bit
timecodes are the reference the 24-bit Lighthouse 2 light times are extended with; an IMU sample
counts once (its u8 sequence number must advance, as libsurvive's `oldcode`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drivers.lighthouse_config import DeviceConfig
from drivers.lighthouse_reports import (
    REPORT_IMU,
    REPORT_LIGHTCAP_LH1,
    REPORT_LIGHTCAP_RAW1,
    REPORT_LIGHTCAP_USB_V1,
    REPORT_LIGHTCAP_V2,
    Gen2Hit,
    Gen2Sync,
    ImuSample,
    LightPulse,
    ReportError,
    imu_samples,
    lightcap_lh1,
    lightcap_raw1,
    lightcap_usb_v1,
)
from drivers.lighthouse_watchman import (
    LH2_AFTER_PULSES,
    REPORT_RF,
    REPORT_RF_TURN_OFF,
    REPORT_RF_X2,
    RF_RAW_MODE_1,
    Mode,
    Watchman,
    rf_packets,
)
from lvmd.sensors.lighthouse_timing import FlashSeen, Gen1Timing, Gen2Timing, SweepAngle, extend_time24


@dataclass(frozen=True)
class Sync:
    """A base station's revolution start as the receiver saw it."""

    gen: int
    channel: int
    timecode: int  # 32-bit 48 MHz counter
    ootx: int  # its OOTX bit
    revolutions: int | None  # since the channel's last accepted sync (0: the first); None: rejected


@dataclass(frozen=True)
class Hit:
    """A photodiode's sweep angle from one base station's plane (libsurvive's `B`/`A` lines)."""

    gen: int
    channel: int  # LH2 channel, LH1 base station as libsurvive numbers them
    sensor: int  # modelPoints index
    timecode: int
    plane: int  # 0, 1 (LH1: the X and Y sweeps)
    angle: float  # rad, libsurvive's convention
    period_s: float
    predicted: bool = False  # LH1: its station's flash was not seen (lighthouse_timing.SweepAngle)


@dataclass(frozen=True)
class Imu:
    sample: ImuSample


Event = Sync | Hit | Imu


@dataclass
class Receiver:
    """Reports in, events out (module docstring); `counters` say what was set aside."""

    config: DeviceConfig | None = None
    last_imu: int = 0
    gen: int | None = None  # 2 once a Lighthouse 2 report came: Lighthouse 1 reports are then ignored
    _imu_seq: int = 0
    gen2: Gen2Timing = field(default_factory=Gen2Timing)
    gen1: Gen1Timing = field(default_factory=Gen1Timing)
    watchman: Watchman = field(default_factory=Watchman)  # a radio device's packet state
    counters: dict[str, int] = field(default_factory=lambda: {"reports": 0, "before_config": 0, "unknown": 0,
                                                              "malformed": 0, "unmapped_sensor": 0,
                                                              "lh1_in_lh2_system": 0, "radio_packets": 0,
                                                              "radio_problems": 0})  # fmt: skip

    def control_request(self, setup: bytes, data: bytes) -> None:
        """A control request the host sent to the device (a radio device's raw mode follows it)."""
        self.watchman.control_request(setup, data)

    def radio_command(self) -> bytes | None:
        """The radio command a live driver should send now, once: raw mode 1 when a radio device's
        light shows Lighthouse 2 (LH2_AFTER_PULSES pulses and no sync flash, libsurvive's rule)."""
        g = self.gen1.counters
        radio_raw0 = self.counters["radio_packets"] > 0 and self.watchman.mode == Mode.RAW0
        return RF_RAW_MODE_1 if radio_raw0 and g["flashes"] == 0 and g["pulses"] >= LH2_AFTER_PULSES else None

    def report(self, data: bytes) -> list[Event]:
        """One input report (its id first)."""
        self.counters["reports"] += 1
        if not data:
            self.counters["malformed"] += 1
            return []
        if self.config is None:
            self.counters["before_config"] += 1
            return []
        try:
            if data[0] == REPORT_IMU:
                return self._imu(data)
            if data[0] == REPORT_LIGHTCAP_RAW1:
                return self._raw1(data)
            if data[0] == REPORT_LIGHTCAP_V2:
                self.gen = 2  # libsurvive's cue that the receiver sees Lighthouse 2 light
                return []
            if data[0] in (REPORT_RF, REPORT_RF_X2):
                return self._radio(data)
            if data[0] == REPORT_RF_TURN_OFF:
                return []
            if data[0] in (REPORT_LIGHTCAP_LH1, REPORT_LIGHTCAP_USB_V1):
                if self.gen == 2:
                    self.counters["lh1_in_lh2_system"] += 1
                    return []
                pulses = lightcap_lh1(data) if data[0] == REPORT_LIGHTCAP_LH1 else lightcap_usb_v1(data)
                return self._pulses(pulses)
        except ReportError:
            self.counters["malformed"] += 1
            return []
        self.counters["unknown"] += 1
        return []

    def _imu(self, data: bytes) -> list[Event]:
        out: list[Event] = []
        for s in imu_samples(data):
            if ((s.sequence - self._imu_seq + 128) & 0xFF) - 128 > 0:  # int8 difference, as libsurvive
                self._imu_seq, self.last_imu = s.sequence, s.timecode
                out.append(Imu(s))
        return out

    def _radio(self, data: bytes) -> list[Event]:
        """A Watchman report's packets (lighthouse_watchman)."""
        out: list[Event] = []
        lh2 = self.gen == 2 or self.watchman.mode != Mode.RAW0
        v1 = self.config is not None and self.config.radio_v1
        for time16, payload in rf_packets(data):
            self.counters["radio_packets"] += 1
            items = self.watchman.packet(time16, payload, self.last_imu, v1, lh2)
            if items.problem:
                self.counters["radio_problems"] += 1
            for s in items.imu:
                self.last_imu = s.timecode
                out.append(Imu(s))
            if items.raw:
                self.gen = 2
                out += self._items(items.raw)
            elif items.pulses and self.gen != 2:
                out += self._pulses(items.pulses)
        return out

    def _raw1(self, data: bytes) -> list[Event]:
        self.gen = 2
        raw = lightcap_raw1(data)
        if raw.problem:
            self.counters["malformed"] += 1
        return self._items(raw.items)

    def _items(self, items: list[Gen2Sync | Gen2Hit]) -> list[Event]:
        out: list[Event] = []
        for item in items:
            t = extend_time24(item.time24, self.last_imu)
            if isinstance(item, Gen2Hit):
                sensor = self.config.photodiode(item.sensor) if self.config else None
                if sensor is None:
                    self.counters["unmapped_sensor"] += 1
                    continue
                a = self.gen2.hit(item.channel, sensor, t, item.half_tick)
                if a is not None:
                    out.append(_hit(2, a))
            else:
                out.append(Sync(2, item.channel, t, item.ootx, self.gen2.sync(item.channel, t)))
        return out

    def _pulses(self, pulses: list[LightPulse]) -> list[Event]:
        out: list[Event] = []
        for p in pulses:
            sensor = self.config.photodiode(p.sensor) if self.config else None
            if sensor is None:
                self.counters["unmapped_sensor"] += 1
                continue
            for e in self.gen1.pulse(sensor, p.timecode, p.length):
                if isinstance(e, FlashSeen):
                    out.append(Sync(1, e.station, e.timecode, e.ootx, None))
                else:
                    out.append(_hit(1, e))
        return out


def _hit(gen: int, a: SweepAngle) -> Hit:
    return Hit(gen, a.channel, a.sensor, a.timecode, a.plane, a.angle, a.period_s, a.predicted)
