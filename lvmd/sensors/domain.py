"""A sensor's operating domain: where it measures as its model says (book §6.3, D1).

A sensor table may give `domain = {d_max, half_angle_deg}` (range and half-angle about the
boresight); an ultrasound sensor has the Cricket cone (book ch. 3: no reception beyond 80° off the
transducer axis or beyond 6 m) and the feasible region of book Table 7.3 (`lvmd.sensors.ultrasound`).
A device can also say so itself by flagging the observation (`DOMAIN_FLAGS`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lvmd.sensors.ultrasound import feasible
from lvmd.site import SensorConfig

#: Observation flags that mean "outside the device's operating domain".
DOMAIN_FLAGS = ("out_of_range", "extrapolated")
#: Cricket cone (book ch. 3): no reception beyond 80° off the transducer axis or beyond 6 m.
US_CONE_DEG = 80.0
US_RANGE_M = 6.0


def off_axis_deg(sensor: SensorConfig, x: np.ndarray) -> tuple[float, float]:
    """(range in m, angle off the boresight in degrees) of point x from the sensor."""
    v = x - sensor.position
    r = float(np.linalg.norm(v))
    return r, float(np.degrees(np.arccos(np.clip(v @ sensor.boresight / max(r, 1e-12), -1.0, 1.0))))


def outside(sensor: SensorConfig, flags: Sequence[str], x: np.ndarray) -> bool | None:
    """Whether an observation of `sensor` with `flags` of a point at x is outside the sensor's
    operating domain; None when the sensor has no domain to check and the device flagged nothing."""
    if any(f in DOMAIN_FLAGS for f in flags):
        return True
    dom = sensor.params.get("domain")
    us = "ultrasound" in sensor.params
    if dom is None and not us:
        return None
    r, ang = off_axis_deg(sensor, x)
    d_max = float(dom.get("d_max", np.inf)) if dom else US_RANGE_M
    half = float(dom.get("half_angle_deg", 180.0)) if dom else US_CONE_DEG
    return r > d_max or ang > half or (us and not bool(feasible(r * 1000.0, ang)))
