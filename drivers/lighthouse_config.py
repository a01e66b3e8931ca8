"""A Lighthouse receiver's configuration (issue 31 item 2): the zlib-compressed JSON every Valve
device (Vive Tracker, Index controller, headset, Watchman) holds, read at start with HID feature
reports, as libsurvive reads it (src/driver_vive.config.h):

- GET_REPORT of feature report 0x10 ("read mode") answers `10 hh ll …`: the compressed length,
  big-endian;
- then GET_REPORT of feature report 0x11, again and again, answers `11 n <n bytes> …`, the next
  n bytes of the stream, until n = 0;
- the bytes are a zlib stream of the JSON text. (libsurvive notes that the stream is sometimes
  two bytes longer than announced.)

`ConfigReader` is the state machine (fed report payloads, no I/O of its own); `feature_reports`
takes them from a usbmon capture's control transfers; `DeviceConfig` is what lvmd needs of the
JSON: the serial, the photodiodes (positions and normals in the device frame, m) and the IMU's
calibration.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.usbmon import UsbRecord

REPORT_CONFIG_READMODE = 0x10
REPORT_CONFIG_READ = 0x11
#: bmRequestType (class, interface, device to host) and bRequest of a HID GET_REPORT
GET_REPORT = (0xA1, 0x01)
FEATURE = 3  # the report type in GET_REPORT's wValue high byte


class ConfigError(ValueError):
    """A configuration stream that does not decompress or is not the JSON of a device."""


#: the models whose radio packets have the first layout on Lighthouse 1 (DeviceConfig.radio_v1)
RADIO_V1_MODELS = frozenset({"Vive Controller MV", "Vive. Controller MV", "VIVE Controller Pro MV",
                             "Vive Tracker MV", "Vive. Tracker MV"})  # fmt: skip


@dataclass
class DeviceConfig:
    """What lvmd uses of a device's configuration JSON (the rest is kept in `raw`)."""

    serial: str
    points: np.ndarray  # (N, 3) photodiode positions, device frame, m (lighthouse_config.modelPoints)
    normals: np.ndarray  # (N, 3) their unit normals (modelNormals)
    imu: dict[str, list[float]] = field(default_factory=dict)  # acc_bias, acc_scale, gyro_bias, gyro_scale
    raw: dict[str, Any] = field(default_factory=dict)
    #: the photodiode number a light report gives → its modelPoints index (channelMap[i] is the
    #: number of photodiode i; libsurvive's `survive_map_sensor_id`); empty: the numbers are the indices
    channel_map: dict[int, int] = field(default_factory=dict)

    @property
    def radio_v1(self) -> bool:
        """The device's radio packets have the first layout on Lighthouse 1 (lighthouse_watchman):
        a Vive wand or a first-generation tracker, by the model libsurvive names them with
        (src/survive_default_devices.c: `model_number`, or `model_name` "Vive Tracker MV")."""
        return (
            str(self.raw.get("model_number", "")) in RADIO_V1_MODELS or self.raw.get("model_name") == "Vive Tracker MV"
        )

    def photodiode(self, reported: int) -> int | None:
        """The modelPoints index of a reported photodiode number, None if the device has none such."""
        k = self.channel_map.get(reported, reported) if self.channel_map else reported
        return k if 0 <= k < len(self.points) and (not self.channel_map or reported in self.channel_map) else None

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> DeviceConfig:
        try:
            serial = str(doc["device_serial_number"])
            lc = doc["lighthouse_config"]
            points = np.asarray(lc["modelPoints"], float).reshape(-1, 3)
            normals = np.asarray(lc["modelNormals"], float).reshape(-1, 3)
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"not a Lighthouse device's configuration: {type(e).__name__} {e}") from None
        if points.shape != normals.shape:
            raise ConfigError(f"{len(points)} photodiode positions but {len(normals)} normals")
        imu_doc = doc.get("imu") or doc  # first-generation devices keep acc_bias… at the top
        imu = {k: [float(v) for v in imu_doc[k]] for k in ("acc_bias", "acc_scale", "gyro_bias", "gyro_scale")
               if k in imu_doc}  # fmt: skip
        try:
            cmap = {int(v): i for i, v in enumerate(lc.get("channelMap") or []) if int(v) >= 0}
        except (TypeError, ValueError):
            raise ConfigError("lighthouse_config.channelMap is not a list of integers") from None
        return cls(serial, points, normals, imu, doc, cmap)


class ConfigReader:
    """Feed it the device's feature-report answers in order; `done` when the stream is complete,
    then `config` (the JSON document) and `device` (a DeviceConfig)."""

    def __init__(self) -> None:
        self.expected: int | None = None
        self._stream = bytearray()
        self.config: dict[str, Any] | None = None

    @property
    def done(self) -> bool:
        return self.config is not None

    def feed(self, report: bytes) -> bool:
        """One feature report's data (its id first); True once the configuration is complete."""
        if self.done or not report:
            return self.done
        if report[0] == REPORT_CONFIG_READMODE and len(report) >= 3:
            self.expected = report[1] << 8 | report[2]
            self._stream.clear()  # a new read starts
        elif report[0] == REPORT_CONFIG_READ and len(report) >= 2 and self.expected is not None:
            n = report[1]
            if n:
                self._stream += report[2 : 2 + n]
            else:
                self.config = self._decode()
        return self.done

    def _decode(self) -> dict[str, Any]:
        if self.expected is not None and len(self._stream) < self.expected:
            raise ConfigError(f"configuration stream of {len(self._stream)} bytes, {self.expected} announced")
        try:
            text = zlib.decompress(bytes(self._stream))
            doc = json.loads(text)
        except (zlib.error, ValueError) as e:
            raise ConfigError(f"configuration stream of {len(self._stream)} bytes does not decode: {e}") from None
        if not isinstance(doc, dict):
            raise ConfigError("the configuration is JSON but not an object")
        return doc

    @property
    def device(self) -> DeviceConfig:
        if self.config is None:
            raise ConfigError("the configuration is not complete")
        return DeviceConfig.from_json(self.config)


def feature_reports(records: Iterable[UsbRecord], bus: int, device: int) -> Iterator[bytes]:
    """The data of every completed GET_REPORT of a feature report of one device, in order: each
    control submission's setup paired with the completion of the same URB that follows it."""
    pending: dict[int, bytes] = {}
    for r in records:
        if r.bus != bus or r.device != device or r.transfer != "control":
            continue
        if r.event == "S" and r.setup is not None:
            pending[r.urb_id] = r.setup
        elif r.event == "C":
            setup = pending.pop(r.urb_id, None)
            if setup is None or (setup[0], setup[1]) != GET_REPORT or setup[3] != FEATURE or not r.data:
                continue
            if r.status == 0:
                yield r.data


def config_from_capture(records: list[UsbRecord], bus: int, device: int) -> DeviceConfig | None:
    """The configuration a capture read from one device (None if it read none)."""
    reader = ConfigReader()
    for report in feature_reports(records, bus, device):
        if reader.feed(report):
            return reader.device
    return None
