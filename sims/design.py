"""Scenario `design`: simulate the cameras of a site file written by `lvmd design --site-out`, so
a designed network can be tried live (`lvmd sim --scenario design --site-in FILE`).

Every `[[sensor]]` with a `camera` table becomes a Wii Remote HID report stream (lvmd has no
driver for other camera models, so every type is imaged through that protocol: its FOV and pixel
noise come from the sensor's own `camera` table, the 1024 × 768 grid and the 40 mm marker's
0.3–6 m range from the Wii chip); one marker A moves on a slow circle in the middle of the
measurement volume, its truth published on the bus.
"""

from __future__ import annotations

import math
import time

import numpy as np

from lvmd.geometry import rotation
from lvmd.sensors.camera import CameraModel
from sims.transport import publish_truth, run_all
from sims.wiimote import WiimoteCamera, WiimoteSimulator


class _Truth:
    def __init__(self, target) -> None:
        self.target, self.bus = target, None

    def run(self, stop, duration_s=None, site="design") -> None:
        t0 = time.monotonic()
        while not stop.wait(0.1):
            t = time.monotonic() - t0
            if duration_s is not None and t >= duration_s:
                break
            if self.bus is not None:
                publish_truth(self.bus, site, "A", self.target(t), time.time_ns(), moving=True)


class DesignRunner:
    def __init__(self, sims: list, truth: _Truth) -> None:
        self.sims, self.truth = sims, truth
        self.stats: dict[str, int] = {}

    @property
    def bus(self):
        return self.truth.bus

    @bus.setter
    def bus(self, b) -> None:
        self.truth.bus = b

    def run(self, stop, duration_s=None, site="design") -> None:
        run_all([*self.sims, self.truth], stop, duration_s, site)
        self.stats = {f"camera-{k}": s.stats for k, s in enumerate(self.sims)}


def build(doc: dict, seed: int = 7, rate_hz: float = 50.0):
    """(site document with devices, runner, transports) for the cameras of `doc`."""
    doc = {k: (list(v) if isinstance(v, list) else dict(v) if isinstance(v, dict) else v) for k, v in doc.items()}
    vol = doc.get("design", {}).get("volume_m", [6.0, 5.0, 3.0])
    centre = np.array([vol[0] / 2, vol[1] / 2, min(1.0, vol[2] / 2)])

    def marker(t: float) -> np.ndarray:
        a = 2 * math.pi * t / 60.0
        return centre + 0.5 * np.array([math.cos(a), math.sin(a), 0.0])

    sims, transports = [], {}
    doc["device"] = list(doc.get("device", []))
    for k, s in enumerate(doc.get("sensor", [])):
        if "camera" not in s:
            continue
        model = CameraModel.from_params(s["camera"])
        cam = WiimoteCamera(
            np.array(s["position"], float),
            rotation(*s.get("rotation", [0, 0, 0])),
            model,
            marker,
            marker_diameter=0.040,
            rate_hz=rate_hz,
            sigma_px=model.sigma_px,
            seed=seed + k,
        )
        sim = WiimoteSimulator(cam)
        sim.plug()
        sims.append(sim)
        dev = f"wii-{s['id']}"
        doc["device"].append({"id": dev, "driver": "wiimote", "transport": sim.url, "sensor": s["id"], "target": "A"})
        transports[dev] = sim.url
    if not sims:
        raise ValueError("the site has no sensor with a `camera` table to simulate")
    return doc, DesignRunner(sims, _Truth(marker)), transports
