"""`lvmd sim`: simulated devices over real OS transports, their site file and ground truth."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from datetime import datetime
from pathlib import Path

from lvmd.cli.args import Subparsers, out_dir, out_file, positive_float
from lvmd.cli.sessions import node_settings, open_bus
from lvmd.cli.signals import stop_event
from lvmd.errors import UsageError
from lvmd.heap import freeze_startup_objects
from lvmd.site import DEFAULT_ENDPOINT
from lvmd.tables import dump_site_toml


def _parse_unplug(specs: list[str]) -> list[tuple[str, float, float]]:
    out = []
    for s in specs:
        try:
            dev, at, dur = s.split(":")
            out.append((dev, float(at), float(dur)))
        except ValueError:
            raise UsageError(f"--unplug {s!r}: expected DEVICE:AT_S:FOR_S, e.g. cricket-A:5:2") from None
    return out


def add_parser(sub: Subparsers) -> None:
    s = sub.add_parser(
        "sim",
        help="serve simulated devices and write their site file",
        description="Simulate a site's devices over real OS transports (ptys) and publish ground truth on "
        "lvm/@v1/<site>/truth/*. Writes the site file that points `lvmd run` at them.",
    )
    s.add_argument("--scenario", default="mscms1", help="scenario name (see `lvmd drivers`); default mscms1")
    s.add_argument("--site-in", help="with --scenario design: the site file of `lvmd design --site-out`")
    s.add_argument(
        "--plan-out",
        metavar="FILE",
        help="with a calibration scenario (mscms1-cal, mscms1-probe-cal): write its plan here",
    )
    s.add_argument("--truth-out", metavar="FILE", help="with a calibration scenario: write the true poses here")
    s.add_argument("--site-out", required=True, help="where to write the site file")
    s.add_argument("--dir", help="directory for the device links (default: a new temporary directory)")
    s.add_argument(
        "--zenoh", default=DEFAULT_ENDPOINT, help=f"the daemon's zenoh endpoint (default {DEFAULT_ENDPOINT})"
    )
    s.add_argument("--seed", type=int, default=7, help="random seed of the world (default 7)")
    s.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a [zenoh] table for publishing ground truth (a secured site's `sim` user); "
        "the site file written still names --zenoh",
    )
    s.add_argument(
        "--nodes",
        type=int,
        choices=(8, 16, 20, 24),
        default=16,
        help="with --scenario mscms1-cal: the topology, beacons at random over the 30 m² ceiling (default 16)",
    )
    s.add_argument(
        "--hold",
        type=positive_float,
        default=30.0,
        metavar="S",
        help="with --scenario mscms1-cal: seconds the artefact is held at each placement (default 30, the book's)",
    )
    s.add_argument(
        "--rough", action="store_true", help="with --scenario mscms1-cal: the placements are not level (not planar)"
    )
    s.add_argument("--clean", action="store_true", help="no late-cycle errors and no reflection outliers")
    s.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    s.add_argument(
        "--unplug",
        action="append",
        default=[],
        metavar="DEV:AT:FOR",
        help="pull device DEV at AT s for FOR s (repeatable), e.g. cricket-A:5:2",
    )
    s.set_defaults(func=run, long_running=True)  # signals stop it (lvmd.cli.signals)


def run(args: argparse.Namespace) -> int:
    from lvmd.bus import client_settings
    from lvmd.site import parse_site
    from lvmd.siteload import check_devices
    from sims import SCENARIOS
    from sims.scenarios import build

    stop = stop_event()  # from here on a signal ends the simulation with its summary
    if args.scenario not in SCENARIOS:
        print(f"lvmd sim: unknown scenario {args.scenario!r}; known: {', '.join(SCENARIOS)}", file=sys.stderr)
        return 2
    out_file(args.site_out, "--site-out")
    for flag, path in (("--plan-out", args.plan_out), ("--truth-out", args.truth_out)):
        if path:
            out_file(path, flag)
    directory = out_dir(args.dir, "--dir") if args.dir else tempfile.mkdtemp(prefix="lvmd-sim-")
    os.makedirs(directory, exist_ok=True)
    if args.scenario == "design" and not args.site_in:
        print("lvmd sim: --scenario design needs --site-in FILE (from `lvmd design --site-out`)", file=sys.stderr)
        return 2
    sc = build(
        args.scenario,
        directory,
        args.zenoh,
        seed=args.seed,
        clean=args.clean,
        site_in=args.site_in,
        unplug=_parse_unplug(args.unplug),
        plan_out=args.plan_out,
        truth_out=args.truth_out,
        nodes=args.nodes,
        hold_s=args.hold,
        rough=args.rough,
    )
    doc = sc.site
    check_devices(parse_site(doc, "<generated>"))  # the simulator never writes a site the daemon would refuse
    tmp = args.site_out + ".tmp"
    Path(tmp).write_text(
        dump_site_toml(
            doc,
            f"Site written by `lvmd sim --scenario {args.scenario}`"
            f" (seed {args.seed}) at {datetime.now().isoformat(timespec='seconds')}",
        )
    )
    os.replace(tmp, args.site_out)
    # ground truth goes to the daemon's endpoint; --zenoh-config gives a secured site's `sim` user
    zen = node_settings(args) or client_settings(args.zenoh)
    bus = open_bus(doc["site"]["name"], zen, stop)  # a client waits for its router, like lvmd run
    if bus is None:
        return 0
    sc.runner.bus = bus
    print(
        f"lvmd sim: scenario {args.scenario}, devices at {', '.join(sc.transports.values())}; "
        f"site file {args.site_out}",
        file=sys.stderr,
        flush=True,
    )
    freeze_startup_objects()  # the simulators stream in real time too (lvmd.heap)
    try:
        sc.runner.run(stop, duration_s=args.duration, site=doc["site"]["name"])
    finally:
        bus.close()
        print(f"lvmd sim: stopped; {json.dumps(sc.runner.stats)}", file=sys.stderr, flush=True)
    return 0
