"""Scenarios `lvmd sim` serves: each builds its simulators and the site file pointing at them."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from lvmd.errors import UsageError


@dataclass
class Scenario:
    name: str
    site: dict
    runner: Any  # .run(stop, duration_s=…, site=…), .stats
    transports: dict[str, str]


@dataclass
class Request:
    """What `lvmd sim` asked for."""

    name: str
    directory: str
    endpoint: str
    seed: int = 7
    clean: bool = False
    unplug: list[tuple[str, float, float]] = field(default_factory=list)
    site_in: str | None = None
    plan_out: str | None = None
    truth_out: str | None = None
    nodes: int = 16  # mscms1-cal: the topology (book §5.5.4: 8, 16, 20, 24)
    hold_s: float = 30.0  # mscms1-cal: seconds at each placement
    rough: bool = False  # mscms1-cal: a support that is not level (breaks procedure 3)

    def unplug_of(self, *devices: str) -> list[tuple[float, float]]:
        """(at, for) of the unplug events naming any of `devices` (one transport serves them all)."""
        return [(at, dur) for dev, at, dur in self.unplug if dev in devices]


def _zenoh(endpoint: str) -> dict:
    return {"mode": "peer", "listen": [endpoint], "connect": []}


def _design(r: Request) -> Scenario:
    import tomllib

    from sims.design import build as build_design

    if r.site_in is None:
        raise UsageError("--scenario design needs --site-in FILE (from `lvmd design --site-out`)")
    with open(r.site_in, "rb") as f:
        doc = tomllib.load(f)
    doc["zenoh"] = _zenoh(r.endpoint)
    doc, runner, transports = build_design(doc, seed=r.seed)
    return Scenario(r.name, doc, runner, transports)


def _mscms1(r: Request) -> Scenario:
    from sims.cricket import CricketRunner, CricketSimulator, mscms1_world, site_document

    world = mscms1_world(seed=r.seed, clean=r.clean)
    sim = CricketSimulator(world, r.directory, unplug=r.unplug)
    return Scenario(
        r.name,
        site_document(world, sim.transports(), endpoint=r.endpoint),
        CricketRunner(sim, world),
        sim.transports(),
    )


def _geocom(r: Request) -> Scenario:
    import numpy as np

    from lvmd.geometry import rotation
    from sims import geocom
    from sims.transport import PtyPort

    port = PtyPort(os.path.join(r.directory, "geocom-1"))
    doc = geocom.site_document(port.link_path, r.endpoint)
    s = doc["sensor"][0]
    inst = geocom.GeoComInstrument(
        np.array(s["position"], float),
        rotation(*s["rotation"]),
        geocom.circle_target(),
        seed=r.seed,
        faults=geocom.Faults() if r.clean else geocom.Faults.realistic(),
    )
    sim = geocom.GeoComSimulator(inst, port, unplug=r.unplug_of("geocom-1"))
    return Scenario(r.name, doc, sim, {"geocom-1": port.link_path})


def _emscon(r: Request) -> Scenario:
    import numpy as np

    from lvmd.geometry import rotation
    from sims import emscon, geocom
    from sims.transport import TcpPort

    port = TcpPort()
    port.plug()  # bind now, so the site file can name the port
    doc = geocom.site_document(port.url, r.endpoint)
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
        seed=r.seed,
        faults=emscon.TrackerFaults() if r.clean else emscon.TrackerFaults.realistic(),
    )
    return Scenario(r.name, doc, emscon.EmsconSimulator(tracker, port), {"emscon-1": port.url})


def _tilt(r: Request) -> Scenario:
    import math

    from sims.inclinometers import TiltSimulator
    from sims.socketcand import SocketcandServer

    srv = SocketcandServer()
    srv.plug()
    doc = {
        "site": {"name": "tilt", "epoch_window_s": 0.01},
        "zenoh": _zenoh(r.endpoint),
        "sensor": [
            {
                "id": "incl-1",
                "system": "probe",
                "kind": "tilt",
                "position": [0.0, 0.0, 0.0],
                "inclinometer": {"resolution_deg": 0.01, "sigma_rad": math.radians(0.01)},
            },
            {"id": "imu-1", "system": "probe", "kind": "tilt", "position": [0.0, 0.0, 0.0], "imu": {"sigma_g": 0.002}},
        ],
        "device": [
            {"id": "cia410-1", "driver": "cia410", "transport": srv.url, "sensor": "incl-1", "node_id": 16},
            {"id": "mm7-1", "driver": "mm7", "transport": srv.url, "sensor": "imu-1"},
        ],
    }
    sim = TiltSimulator(srv, unplug=r.unplug_of("can", "cia410-1", "mm7-1"))
    return Scenario(r.name, doc, sim, {"cia410-1": srv.url, "mm7-1": srv.url})


def _rlat(r: Request) -> Scenario:
    from sims.rlat import RlatSimulator, default_network
    from sims.rlat import site_document as rlat_site
    from sims.socketcand import SocketcandServer

    srv = SocketcandServer()
    srv.plug()
    net = default_network(seed=r.seed, occlusion=0.0 if r.clean else 0.01)
    sim = RlatSimulator(net, srv, unplug=r.unplug_of("rlat-1"))
    return Scenario(r.name, rlat_site(net, srv.url, r.endpoint), sim, {"rlat-1": srv.url})


def _lighthouse_deck(r: Request) -> Scenario:
    from sims.lighthouse_deck import lighthouse_deck_scenario

    doc, sim, transports = lighthouse_deck_scenario(r.directory, r.endpoint, r.seed, 0.0 if r.clean else 1e-4)
    return Scenario(r.name, doc, sim, transports)


def _lighthouse_usb(r: Request) -> Scenario:
    from sims.lighthouse_usb import lighthouse_usb_scenario

    doc, sim, transports = lighthouse_usb_scenario(r.endpoint, r.seed, r.unplug_of("tracker-1"))
    return Scenario(r.name, doc, sim, transports)


def _lighthouse_radio(r: Request) -> Scenario:
    from sims.lighthouse_radio import lighthouse_radio_scenario

    doc, sim, transports = lighthouse_radio_scenario(r.endpoint, r.seed, r.unplug_of("tracker-1"))
    return Scenario(r.name, doc, sim, transports)


def _mscms1_probe_cal(r: Request) -> Scenario:
    from sims.mscms1_probe_cal import build as build_cal

    doc, runner, transports = build_cal(r.directory, r.endpoint, r.seed, r.clean, r.plan_out, r.truth_out)
    return Scenario(r.name, doc, runner, transports)


def _mscms1_cal(r: Request) -> Scenario:
    from sims.mscms1_cal import build as build_cal

    doc, runner, transports = build_cal(
        r.directory, r.endpoint, r.seed, r.clean, r.plan_out, r.truth_out, r.nodes, r.hold_s, not r.rough
    )
    return Scenario(r.name, doc, runner, transports)


def _workshop_cal(r: Request) -> Scenario:
    from sims.workshop_cal import build as build_cal

    doc, runner, transports = build_cal(r.directory, r.endpoint, r.seed, r.clean, r.plan_out, r.truth_out)
    return Scenario(r.name, doc, runner, transports)


def _cameras_cal(r: Request) -> Scenario:
    from sims.cameras_cal import build as build_cal

    doc, runner, transports = build_cal(r.directory, r.endpoint, r.seed, r.clean, r.plan_out, r.truth_out)
    return Scenario(r.name, doc, runner, transports)


def _workshop(r: Request) -> Scenario:
    from sims.workshop import build as build_workshop

    full = r.name == "workshop-full"  # benchmarks/pipeline.py sets its own [fusion]
    doc, runner, transports, _ = build_workshop(
        r.directory, r.endpoint, seed=r.seed, clean=r.clean, rates="full" if full else "book", tracked=not full
    )
    return Scenario(r.name, doc, runner, transports)


#: scenario → (builder, the device names `--unplug` may pull)
BUILDERS: dict[str, tuple[Callable[[Request], Scenario], tuple[str, ...]]] = {
    "mscms1": (_mscms1, ("cricket-A", "cricket-B")),
    "geocom": (_geocom, ("geocom-1",)),
    "emscon": (_emscon, ()),
    "tilt": (_tilt, ("can", "cia410-1", "mm7-1")),
    "rlat": (_rlat, ("rlat-1",)),
    "lighthouse-deck": (_lighthouse_deck, ()),
    "lighthouse-usb": (_lighthouse_usb, ("tracker-1",)),
    "lighthouse-radio": (_lighthouse_radio, ("tracker-1",)),
    "workshop": (_workshop, ()),
    "workshop-full": (_workshop, ()),
    "design": (_design, ()),
    "mscms1-cal": (_mscms1_cal, ()),
    "mscms1-probe-cal": (_mscms1_probe_cal, ()),
    "workshop-cal": (_workshop_cal, ()),
    "cameras-cal": (_cameras_cal, ()),
}

#: scenarios that write a calibration plan and its truth (--plan-out, --truth-out)
CALIBRATION_SCENARIOS = ("mscms1-cal", "mscms1-probe-cal", "workshop-cal", "cameras-cal")


def build(
    name: str,
    directory: str,
    endpoint: str,
    seed: int = 7,
    clean: bool = False,
    unplug: list[tuple[str, float, float]] | None = None,
    site_in: str | None = None,
    plan_out: str | None = None,
    truth_out: str | None = None,
    nodes: int = 16,
    hold_s: float = 30.0,
    rough: bool = False,
) -> Scenario:
    """The simulators of scenario `name` (sims.SCENARIOS) and their site document. An `unplug`
    event naming a device the scenario cannot pull is a UsageError, not ignored; so is a plan or
    truth asked of a scenario that has none."""
    if name not in BUILDERS:
        raise KeyError(name)
    builder, pullable = BUILDERS[name]
    wrong = sorted({dev for dev, _, _ in unplug or []} - set(pullable))
    if wrong:
        can = f"it can pull {', '.join(pullable)}" if pullable else "it has no device to pull"
        raise UsageError(f"--unplug {', '.join(wrong)}: scenario {name} has no such device ({can})")
    if (plan_out or truth_out) and name not in CALIBRATION_SCENARIOS:
        raise UsageError(
            f"--plan-out/--truth-out: scenario {name} is no calibration session ({', '.join(CALIBRATION_SCENARIOS)})"
        )
    request = Request(
        name, directory, endpoint, seed, clean, list(unplug or []), site_in, plan_out, truth_out, nodes, hold_s, rough
    )
    return builder(request)
