"""A Lighthouse receiver's accelerometer as its body's inclinometer (issue 31 items 2 and 4): each
IMU sample → a `tilt` observation (roll, pitch) of the sensor `<serial>:imu`, whose frame in the
body's (the configuration's modelPoints frame) is the configuration's `imu.plus_x`, `imu.plus_z`.

- The specific force, in g: (raw · k − acc_bias / 1000) · acc_scale, k = 1/8192 for a headset and
  2/8192 for every other device (libsurvive's src/survive_default_devices.c and
  survive_process.c; it calls the /1000 "odd but seems right": the bias's unit is not documented,
  and at 1e-4 g it moves the tilt by 0.006° at most). At rest it points up, so roll = atan2(u_y,
  u_z) and pitch = atan2(−u_x, √(u_y² + u_z²)) of its direction u (lvmd.fusion.equations.tilt_of,
  DESIGN.md's inclinometer convention).
- σ: per device, the robust spread (1.4826 × MAD) of each axis's change between successive samples
  over the capture, divided by √2 (a still device's noise; a moving one's few samples move the
  median little), as a direction error σ_u = σ_counts / |a|: σ_pitch = σ_u and
  σ_roll = σ_u / √(u_y² + u_z²).
- Checked on the LH2 capture: the tracker's "up" through plus_x/plus_z and each base station's
  OOTX "up" vector through its calibrated pose agree within 0.5° in the tracker's frame
  (tests/e2e/test_lighthouse_usbmon.py), which fixes both frame conventions independently.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import numpy as np

from drivers.lighthouse_capture import CaptureEvent
from drivers.lighthouse_config import DeviceConfig
from drivers.lighthouse_receiver import Imu
from drivers.lighthouse_reports import ImuSample
from lvmd.geometry import angles_of
from lvmd.model import Observation
from lvmd.sensors.lighthouse_timing import TICK_HZ

SAMPLES_FOR_SIGMA = 20


def imu_rotation(cfg: DeviceConfig) -> np.ndarray | None:
    """The IMU's axes in the body frame (columns plus_x, plus_y = plus_z × plus_x, plus_z),
    orthonormalised; else the rotation of a first-generation device's `trackref_from_imu`
    (qx, qy, qz, qw, then the position: libsurvive's `vive_json_pose_to_survive_pose`); None
    without either."""
    imu = cfg.raw.get("imu", {})
    if not isinstance(imu, dict) or "plus_x" not in imu:
        return _trackref_from_imu(cfg.raw.get("trackref_from_imu"))
    try:
        px, pz = np.asarray(imu["plus_x"], float), np.asarray(imu["plus_z"], float)
    except (KeyError, TypeError, ValueError):
        return None
    if px.shape != (3,) or pz.shape != (3,):
        return None
    pz = pz / np.linalg.norm(pz)
    px = px - (px @ pz) * pz
    px /= np.linalg.norm(px)
    return np.stack([px, np.cross(pz, px), pz], -1)


def _trackref_from_imu(pose: Any) -> np.ndarray | None:
    try:
        q = np.asarray(pose, float)[:4]
    except (TypeError, ValueError):
        return None
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        return None
    from scipy.spatial.transform import Rotation  # scalar-last, as the configuration writes it

    return np.asarray(Rotation.from_quat(q).as_matrix())


def specific_force(cfg: DeviceConfig, raw: np.ndarray) -> np.ndarray:
    """(…, 3) in g from raw counts (module docstring)."""
    k = (1 if str(cfg.raw.get("device_class", "")).lower() == "hmd" else 2) / 8192
    bias = np.asarray(cfg.imu.get("acc_bias", [0.0, 0.0, 0.0])) / 1000
    scale = np.asarray(cfg.imu.get("acc_scale", [1.0, 1.0, 1.0]))
    return (np.asarray(raw, float) * k - bias) * scale


def roll_pitch(u: np.ndarray) -> np.ndarray:
    return np.stack([np.arctan2(u[..., 1], u[..., 2]), np.arctan2(-u[..., 0], np.hypot(u[..., 1], u[..., 2]))], -1)


def accel_sigma_counts(raw: np.ndarray) -> float:
    """σ of an accelerometer count (module docstring): the robust spread of each axis's change
    between successive samples of `raw` (N, 3), over √2, the median over the axes."""
    d = np.diff(raw, axis=0)
    return float(np.median(1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0))) / math.sqrt(2)


def tilts(cfg: DeviceConfig, raw: np.ndarray, sigma_counts: float) -> tuple[np.ndarray, np.ndarray]:
    """(roll, pitch) (N, 2) of raw accelerometer samples (N, 3) and their σ (N, 2) (module
    docstring; at least half a count, the quantisation)."""
    a = specific_force(cfg, raw)
    u = a / np.linalg.norm(a, axis=1)[:, None]
    sigma_u = max(sigma_counts, 0.5) / np.linalg.norm(raw, axis=1)
    return roll_pitch(u), np.stack([sigma_u / np.hypot(u[:, 1], u[:, 2]), sigma_u], -1)


def tilt_observation(site: str, serial: str, s: ImuSample, t_ns: int, rp, sigma) -> Observation:
    """A `tilt` observation of the device's IMU, its target the body (the serial)."""
    raw: dict[str, Any] = {"lighthouse_imu": {"serial": serial, "accel": list(s.accel), "gyro": list(s.gyro),
                                              "timecode": s.timecode, "sequence": s.sequence}}  # fmt: skip
    return Observation(site, tilt_id(serial), serial, t_ns, 0, "tilt", {"roll": float(rp[0]), "pitch": float(rp[1])},
                       np.diag(np.square(sigma)), raw, s.timecode)  # fmt: skip


def tilt_id(serial: str) -> str:
    return f"{serial}:imu"


def imu_tilts(events: list[CaptureEvent], longs: list[int], offsets: dict[int, int], site: str,
              counters) -> list[tuple[int, Observation]]:  # fmt: skip
    """The tilt observations of every device with a configuration and an IMU frame."""
    per_dev: dict[int, list[tuple[CaptureEvent, int]]] = defaultdict(list)
    for ev, tc in zip(events, longs, strict=True):
        if isinstance(ev.event, Imu) and ev.device.receiver.config is not None:
            per_dev[id(ev.device)].append((ev, tc))
    out = []
    for items in per_dev.values():
        dev = items[0][0].device
        cfg = dev.receiver.config
        assert cfg is not None
        if imu_rotation(cfg) is None or len(items) < SAMPLES_FOR_SIGMA:
            counters["imu_without_frame_or_samples"] += len(items)
            continue
        samples = [it[0].event.sample for it in items if isinstance(it[0].event, Imu)]
        raw = np.asarray([sm.accel for sm in samples], dtype=float)
        rp, sig = tilts(cfg, raw, accel_sigma_counts(raw))
        for (ev, tc), v, sg in zip(items, rp, sig, strict=True):
            s = ev.event.sample if isinstance(ev.event, Imu) else None
            assert s is not None
            t_ns = offsets[id(dev)] + int(tc * 1e9 / TICK_HZ)
            out.append((t_ns, tilt_observation(site, cfg.serial, s, t_ns, v, sg)))
    return out


def tilt_sensor(cfg: DeviceConfig, observations: list[Observation]) -> tuple[dict, dict] | None:
    """The site's tilt sensor table of a device and what its body table gains (`tilt`,
    `tilt_rotation`), when its IMU gave observations."""
    R = imu_rotation(cfg)
    sid = tilt_id(cfg.serial)
    if R is None or not any(o.sensor == sid for o in observations):
        return None
    sensor = {"id": sid, "system": "lighthouse", "kind": "tilt", "position": [0.0, 0.0, 0.0]}
    return sensor, {"tilt": sid, "tilt_rotation": [float(v) for v in angles_of(R)]}
