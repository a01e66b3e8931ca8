"""Scenario `cameras-cal`: book §5.6's marker walk through the cameras' real protocols — the
workshop's 12 IR cameras (11 Wii Remote HID report streams, 1 PixArt module on a pty) around the
6 × 5 m room, each with its own lens (focal length within ±2 % of the nominal, principal point
within ±8 px, radial distortion k1 in [−0.08, 0.02]) while the site file states the nominal lens
and a drawing's poses (±50 mm, ±2°). One 40 mm marker is held at `N_WALK` random positions in the
working volume for `HOLD_S` each, after the 3-marker artefact's three markers (their positions in
the user frame known: the plan's `pose`, frame and scale).

`--plan-out`: method cameras, the marker as a one-target body, a station per hold (its window
0.2 s inside it). `--truth-out`: every camera's true pose and lens, every marker position."""

from __future__ import annotations

import math
import os
import time

import numpy as np

from lvmd.sensors.camera import CameraModel
from sims.pixart_serial import PixartSerialSimulator
from sims.session_files import write_session_files
from sims.transport import PtyPort, run_all
from sims.wiimote import WiimoteCamera, WiimoteSimulator
from sims.workshop import CAMERA, _angles_of, _look_at

N_WALK = 60
HOLD_S, MOVE_S, LEAD_S, MARGIN_S = 1.0, 0.3, 3.0, 0.2
ARTEFACT = ((2.75, 2.25, 1.0), (3.35, 2.25, 1.0), (2.75, 2.85, 1.0))
PERTURB_M, PERTURB_RAD = 0.05, math.radians(2.0)


class MarkerWalk:
    """The marker at each position for HOLD_S, gone while it is carried to the next (MOVE_S)."""

    def __init__(self, points: list[np.ndarray]) -> None:
        self.points = points

    def windows(self) -> list[tuple[float, float]]:
        return [
            (LEAD_S + k * (HOLD_S + MOVE_S), LEAD_S + k * (HOLD_S + MOVE_S) + HOLD_S) for k in range(len(self.points))
        ]

    def at(self, t: float) -> np.ndarray:
        k = int((t - LEAD_S) // (HOLD_S + MOVE_S))
        if t < LEAD_S or k >= len(self.points) or t - LEAD_S - k * (HOLD_S + MOVE_S) > HOLD_S:
            return np.zeros((0, 3))
        return self.points[k][None]

    @property
    def duration_s(self) -> float:
        return self.windows()[-1][1] + 1.0


class CamerasCalRunner:
    def __init__(self, sims, walk: MarkerWalk, plan_of, truth: dict, plan_out, truth_out) -> None:
        self.sims, self.walk, self.plan_of, self.truth = sims, walk, plan_of, truth
        self.plan_out, self.truth_out = plan_out, truth_out
        self.bus = None

    @property
    def stats(self) -> dict:
        return {type(s).__name__ + f"-{i}": getattr(s, "stats", {}) for i, s in enumerate(self.sims)}

    def run(self, stop, duration_s=None, site="cameras-cal") -> None:
        t0_ns = time.time_ns()
        write_session_files("cameras-cal", self.plan_out, self.plan_of(t0_ns), self.truth_out, self.truth)
        run_all(self.sims, stop, duration_s or self.walk.duration_s, site)


def _add_camera(k: int, rng, walk: MarkerWalk, directory: str, seed: int, clean: bool, doc: dict, sims: list) -> dict:
    """Camera k of the ring: its simulator (with its own lens), its site table (nominal lens,
    drawing pose) and device; returns its truth."""
    a = 2 * math.pi * k / 12
    C = np.array([3.0 + 3.4 * math.cos(a), 2.5 + 2.9 * math.sin(a), 2.8])
    R = _look_at(C, [3.0, 2.5, 1.2])
    lens = CameraModel(
        f=(1236.0 * (1 + rng.uniform(-0.02, 0.02)),) * 2,
        c=(512.0 + rng.uniform(-8, 8), 384.0 + rng.uniform(-8, 8)),
        k=(rng.uniform(-0.08, 0.02), 0.0, 0.0, 0.0, 0.0),
    )
    sid = f"cam-{k + 1:02d}"
    cam = WiimoteCamera(
        C,
        R,
        lens,
        walk.at,
        marker_diameter=0.040,
        rate_hz=50.0,
        seed=seed + 100 + k,
        false_blob=0.0 if clean else 0.002,
    )
    ang = np.array(_angles_of(R))
    doc["sensor"].append(
        {
            "id": sid,
            "system": "MScMS-II",
            "kind": "angles",
            "position": [float(v) for v in C + rng.uniform(-PERTURB_M, PERTURB_M, 3)],
            "rotation": [float(v) for v in ang + rng.uniform(-PERTURB_RAD, PERTURB_RAD, 3)],
            "sigma": {"theta": 1e-3, "phi": 1e-3},
            "camera": CAMERA,
            "driver": "pixart-serial" if k == 11 else "wiimote",
        }
    )
    truth = {
        "id": sid,
        "position": [float(v) for v in C],
        "rotation": [float(v) for v in ang],
        "f": lens.f[0],
        "c": list(lens.c),
        "k": list(lens.k),
    }
    if k == 11:
        port = PtyPort(os.path.join(directory, "pixart-1"))
        sims.append(PixartSerialSimulator(cam, port))
        doc["device"].append(
            {"id": "pixart-1", "driver": "pixart-serial", "transport": port.link_path, "sensor": sid, "target": "M"}
        )
    else:
        sim = WiimoteSimulator(cam)
        sim.plug()
        sims.append(sim)
        doc["device"].append(
            {"id": f"wii-{k + 1:02d}", "driver": "wiimote", "transport": sim.url, "sensor": sid, "target": "M"}
        )
    return truth


def build(directory: str, endpoint: str, seed: int, clean: bool, plan_out: str | None, truth_out: str | None):
    """(site document with the nominal lens and drawing-like poses, runner, transports)."""
    rng = np.random.default_rng(seed)
    points = [np.array(p) for p in ARTEFACT] + [
        np.array([rng.uniform(1.8, 4.2), rng.uniform(1.4, 3.6), rng.uniform(0.5, 2.0)]) for _ in range(N_WALK)
    ]
    walk = MarkerWalk(points)
    doc: dict = {
        "site": {"name": "cameras-cal", "epoch_window_s": 0.01},
        "zenoh": {"mode": "peer", "listen": [endpoint], "connect": []},
        "sensor": [],
        "device": [],
    }
    sims: list = []
    truth_cams = [_add_camera(k, rng, walk, directory, seed, clean, doc, sims) for k in range(12)]
    truth = {"site": {"name": "cameras-cal"}, "sensor": truth_cams, "marker": [[float(v) for v in p] for p in points]}

    def plan_of(t0_ns: int) -> dict:
        stations = []
        for k, ((a, b), p) in enumerate(zip(walk.windows(), points, strict=True)):
            st = {
                "id": f"s{k + 1}",
                "body": "marker",
                "t_start_ns": t0_ns + int((a + MARGIN_S) * 1e9),
                "t_end_ns": t0_ns + int((b - MARGIN_S) * 1e9),
            }
            if k < len(ARTEFACT):  # the artefact's markers: their positions in the user frame
                st["pose"] = [float(v) for v in p] + [0.0, 0.0, 0.0]
            stations.append(st)
        return {
            "calibration": {
                "method": "cameras",
                "id": "cameras-cal",
                "estimate": ["cam-*"],
                "datum": "fixed",
                "body": [{"id": "marker", "targets": {"M": [0.0, 0.0, 0.0]}}],
                "station": stations,
            }
        }

    return (
        doc,
        CamerasCalRunner(sims, walk, plan_of, truth, plan_out, truth_out),
        {d["id"]: d["transport"] for d in doc["device"]},
    )
