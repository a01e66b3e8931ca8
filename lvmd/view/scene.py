"""What the page draws of a site and of a point: sensors with their boresight and field of view,
covariance ellipsoids by eigen-decomposition, U(k=2). Pure functions of lvmd's own objects; the
page only scales and projects what they return."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lvmd.site import Site

#: the Cricket cone (book ch. 3) for an ultrasound sensor without its own `domain`
US_CONE_DEG, US_RANGE_M = 80.0, 6.0


def field_of_view(sensor) -> dict[str, Any]:
    """The drawn field of view: a camera's frustum from its lens (half-angles atan(c/f) about the
    principal point, as far as the image's edges), a cone from a `domain` or the Cricket cone, or
    `none` for an instrument that sees all round (a laser tracker, a rotary laser)."""
    cam = sensor.params.get("camera")
    if cam and "size" in cam and "f" in cam:
        w, h = (float(v) for v in cam["size"])
        fx, fy = (float(v) for v in cam["f"])
        cx, cy = (float(v) for v in cam.get("c", (w / 2, h / 2)))
        return {
            "type": "frustum",
            # left, right, bottom, top edges of the image as tangents in the camera frame
            "tan": [-cx / fx, (w - cx) / fx, -cy / fy, (h - cy) / fy],
            "range_m": None,
        }
    dom = sensor.params.get("domain")
    if dom:
        half = float(dom.get("half_angle_deg", 180.0))
        d_max = dom.get("d_max")
        if half < 90.0:
            return {"type": "cone", "half_deg": half, "range_m": None if d_max is None else float(d_max)}
        return {"type": "none", "range_m": None if d_max is None else float(d_max)}
    if "ultrasound" in sensor.params:
        return {"type": "cone", "half_deg": US_CONE_DEG, "range_m": US_RANGE_M}
    return {"type": "none", "range_m": None}


def devices_of_sensor(site: Site, sensor_id: str) -> list[str]:
    """The devices that measure with a sensor: the one whose `sensor` option names it, else every
    device of the sensor's driver (a Cricket beacon is heard by each listener), else, for a sensor
    that names no driver (MScMS-I's beacons), every device not bound to one sensor of its own."""
    named = [d.id for d in site.devices.values() if d.options.get("sensor") == sensor_id]
    if named:
        return named
    driver = site.sensors[sensor_id].driver
    if driver is not None:
        return [d.id for d in site.devices.values() if d.driver == driver]
    return [d.id for d in site.devices.values() if "sensor" not in d.options]


def scene_of(site: Site) -> dict[str, Any]:
    """The site's geometry for the page: every sensor with a pose in the site frame (an
    inclinometer rides on its body and is not drawn), targets, probes and bodies."""
    sensors = []
    for s in site.sensors.values():
        if s.kind == "tilt":
            continue
        sensors.append(
            {
                "id": s.id,
                "system": s.system,
                "kind": s.kind,
                "position": [float(v) for v in s.position],
                # columns of R: the sensor's local axes in the site frame (DESIGN.md §4); z the boresight
                "axes": [[float(v) for v in s.R[:, i]] for i in range(3)],
                "fov": field_of_view(s),
                "devices": devices_of_sensor(site, s.id),
                "calibrated": s.calibration,
            }
        )
    tips = [p.tip for p in site.probes.values()] + [b.tip for b in site.bodies.values() if b.tip]
    targets = sorted({str(d.options["target"]) for d in site.devices.values() if "target" in d.options})
    for p in site.probes.values():
        targets += [t for t in p.targets if t not in targets]
    for b in site.bodies.values():
        targets += [t for t in b.targets if t not in targets]
    return {
        "site": site.name,
        "sensors": sensors,
        "targets": targets,
        "tips": tips,
        "probes": [{"id": p.id, "targets": list(p.targets), "tip": p.tip} for p in site.probes.values()],
        "bounds": _bounds(site),
    }


def _bounds(site: Site) -> list[list[float]]:
    """The box the sensors span (m), for the page's first camera and its grid."""
    pos = np.array([s.position for s in site.sensors.values() if s.kind != "tilt"] or [np.zeros(3)])
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    lo[2] = min(lo[2], 0.0)  # the floor is in view
    return [[float(v) for v in lo], [float(v) for v in hi]]


def ellipsoid_axes(cov: np.ndarray) -> list[list[float]] | None:
    """The 1σ semi-axes of the covariance ellipsoid xᵀΣ⁻¹x = 1: eigenvectors scaled by √λ (largest
    first). The page draws k times them. None for a covariance that is not positive semi-definite."""
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        return None
    lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
    if lam[0] < -1e-12 * max(1.0, float(lam[-1])):
        return None
    order = np.argsort(lam)[::-1]
    return [[float(v) for v in vec[:, i] * math.sqrt(max(float(lam[i]), 0.0))] for i in order]


def point_summary(d: dict[str, Any]) -> dict[str, Any]:
    """One lvm.point/1 object as the page shows it: x in mm, U(k=2) = 2·√tr Σ (book eq. 8.90) in mm,
    the ellipsoid's semi-axes (m), and each failed check with its statistic and threshold."""
    x, cov = d.get("x"), d.get("cov")
    out: dict[str, Any] = {
        "target": d.get("target"),
        "t_ns": d.get("t_ns"),
        "verdict": d.get("verdict"),
        "method": d.get("method"),
        "n_obs": d.get("n_obs"),
        "n_sensors": len(d.get("sensors") or ()),
        "dof": d.get("dof"),
        "chi2": d.get("chi2"),
        "s0": d.get("s0"),
        "x": None,
        "x_mm": None,
        "U_mm": None,
        "axes": None,
        "failed": [
            {
                "name": c.get("name"),
                "statistic": c.get("statistic"),
                "threshold": c.get("threshold"),
                "warning": "warning only" in str(c.get("detail", "")),
            }
            for c in d.get("checks") or ()
            if isinstance(c, dict) and c.get("passed") is False
        ],
    }
    if x is not None:
        out["x"] = [float(v) for v in x]
        out["x_mm"] = [1000.0 * float(v) for v in x]
    if cov is not None:
        c = np.asarray(cov, dtype=float)
        if c.shape == (3, 3):
            out["U_mm"] = 2000.0 * math.sqrt(max(float(np.trace(c)), 0.0))
            out["axes"] = ellipsoid_axes(c)
    return out
