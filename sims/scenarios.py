"""Scenarios `lvmd sim` serves: each builds its simulators and the site file pointing at them."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any


@dataclass
class Scenario:
    name: str
    site: dict
    runner: Any  # .run(stop, duration_s=…, site=…), .stats
    transports: dict[str, str]


def build(
    name: str,
    directory: str,
    endpoint: str,
    seed: int = 7,
    clean: bool = False,
    unplug: list[tuple[str, float, float]] | None = None,
    site_in: str | None = None,
) -> Scenario:
    unplug = unplug or []
    if name == "design":
        import tomllib

        from sims.design import build as build_design

        with open(site_in, "rb") as f:
            doc = tomllib.load(f)
        doc["zenoh"] = {"mode": "peer", "listen": [endpoint], "connect": []}
        doc, runner, transports = build_design(doc, seed=seed)
        return Scenario(name, doc, runner, transports)
    if name == "mscms1":
        from sims.cricket import CricketSimulator, mscms1_world, site_document

        world = mscms1_world(seed=seed, clean=clean)
        sim = CricketSimulator(world, directory, unplug=unplug)
        return Scenario(
            name,
            site_document(world, sim.transports(), endpoint=endpoint),
            _CricketRunner(sim, world),
            sim.transports(),
        )
    if name == "geocom":
        from lvmd.geometry import rotation
        from sims import geocom
        from sims.transport import PtyPort

        port = PtyPort(os.path.join(directory, "geocom-1"))
        doc = geocom.site_document(port.link_path, endpoint)
        s = doc["sensor"][0]
        inst = geocom.GeoComInstrument(
            __import__("numpy").array(s["position"], float),
            rotation(*s["rotation"]),
            geocom.circle_target(),
            seed=seed,
            faults=geocom.Faults() if clean else geocom.Faults.realistic(),
        )
        sim = geocom.GeoComSimulator(inst, port, unplug=[(at, dur) for dev, at, dur in unplug if dev == "geocom-1"])
        return Scenario(name, doc, sim, {"geocom-1": port.link_path})
    if name == "emscon":
        import numpy as np

        from lvmd.geometry import rotation
        from sims import emscon, geocom
        from sims.transport import TcpPort

        port = TcpPort()
        port.plug()  # bind now, so the site file can name the port
        doc = geocom.site_document(port.url, endpoint)
        doc["site"]["name"] = "emscon"
        dev = doc["device"][0]
        dev.update(id="emscon-1", driver="emscon")
        for k in ("full", "crc", "program"):
            dev.pop(k, None)
        s = doc["sensor"][0]
        tracker = emscon.Tracker(
            np.array(s["position"], float),
            rotation(*s["rotation"]),
            geocom.circle_target(),
            seed=seed,
            faults=emscon.TrackerFaults() if clean else emscon.TrackerFaults.realistic(),
        )
        return Scenario(name, doc, emscon.EmsconSimulator(tracker, port), {"emscon-1": port.url})
    if name == "tilt":
        import math

        from sims.inclinometers import TiltSimulator
        from sims.socketcand import SocketcandServer

        srv = SocketcandServer()
        srv.plug()
        doc = {
            "site": {"name": "tilt", "epoch_window_s": 0.01},
            "zenoh": {"mode": "peer", "listen": [endpoint], "connect": []},
            "sensor": [
                {
                    "id": "incl-1",
                    "system": "probe",
                    "kind": "tilt",
                    "position": [0.0, 0.0, 0.0],
                    "inclinometer": {"resolution_deg": 0.01, "sigma_rad": math.radians(0.01)},
                },
                {
                    "id": "imu-1",
                    "system": "probe",
                    "kind": "tilt",
                    "position": [0.0, 0.0, 0.0],
                    "imu": {"sigma_g": 0.002},
                },
            ],
            "device": [
                {"id": "cia410-1", "driver": "cia410", "transport": srv.url, "sensor": "incl-1", "node_id": 16},
                {"id": "mm7-1", "driver": "mm7", "transport": srv.url, "sensor": "imu-1"},
            ],
        }
        sim = TiltSimulator(srv, unplug=[(at, dur) for dev, at, dur in unplug if dev in ("can", "cia410-1", "mm7-1")])
        return Scenario(name, doc, sim, {"cia410-1": srv.url, "mm7-1": srv.url})
    if name == "rlat":
        from sims.rlat import RlatSimulator, default_network
        from sims.rlat import site_document as rlat_site
        from sims.socketcand import SocketcandServer

        srv = SocketcandServer()
        srv.plug()
        net = default_network(seed=seed, occlusion=0.0 if clean else 0.01)
        sim = RlatSimulator(net, srv, unplug=[(at, dur) for dev, at, dur in unplug if dev == "rlat-1"])
        return Scenario(name, rlat_site(net, srv.url, endpoint), sim, {"rlat-1": srv.url})
    if name in ("workshop", "workshop-full"):
        from sims.workshop import build as build_workshop

        doc, runner, transports = build_workshop(
            directory, endpoint, seed=seed, clean=clean, rates="full" if name == "workshop-full" else "book"
        )
        return Scenario(name, doc, runner, transports)
    raise KeyError(name)


class _CricketRunner:
    def __init__(self, sim, world) -> None:
        self.sim, self.world = sim, world

    @property
    def bus(self):
        return self.sim.bus

    @bus.setter
    def bus(self, b) -> None:
        self.sim.bus = b

    @property
    def stats(self):
        return self.world.stats

    def run(self, stop, duration_s=None, site="mscms1") -> None:
        self.sim.run(stop, duration_s=duration_s, site=site)
