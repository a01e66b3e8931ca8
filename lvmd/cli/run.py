"""`lvmd run`: the daemon (drivers, fusion, status) for a site file or a site from the bus."""

from __future__ import annotations

import argparse
import json
import sys

from lvmd.cli.args import Subparsers, out_dir, positive_float
from lvmd.cli.console import format_point, journal_fields
from lvmd.cli.sessions import as_client, node_settings, open_bus, site_from_bus
from lvmd.cli.signals import stop_event
from lvmd.site import OBS_WIRES, POINT_WIRES
from lvmd.siteload import load_site


def add_parser(sub: Subparsers) -> None:
    r = sub.add_parser(
        "run",
        help="run drivers and fusion for a site",
        description="Run the daemon: one driver per device of the site file, the fusion loop, status and "
        "liveliness on zenoh.",
    )
    r.add_argument("--site", help="site file (TOML, DESIGN.md §7)")
    r.add_argument(
        "--site-from-bus",
        metavar="NAME",
        help="instead of --site: take site NAME from the config queryable (a node joining late)",
    )
    r.add_argument(
        "--wait-config",
        type=positive_float,
        default=30.0,
        metavar="S",
        help="with --site-from-bus: wait this long for an answer (default 30 s)",
    )
    r.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="this node's own [zenoh] table (TOML: endpoints, tls, user, password_file), replacing the site's",
    )
    r.add_argument(
        "--role",
        choices=["all", "acquire", "fuse"],
        default="all",
        help="all (default): drivers and fusion; acquire: drivers only; fuse: fusion only",
    )
    r.add_argument("--devices", help="with --role acquire: only these devices (ID,...), e.g. the ones on this host")
    r.add_argument(
        "--targets",
        help="with --role fuse: only these targets (ID,...; a probe's go together), "
        "so several fusion nodes share a site",
    )
    r.add_argument(
        "--obs-wire",
        choices=OBS_WIRES,
        help="how this node's devices publish observations (default: the site's [zenoh] obs_wire, else auto): "
        "auto (batches, and lvm.obs/1 on obs/<sensor> while a subscriber matches it), "
        "batch (lvm.obsbatch/1 on obsbatch/<device>), json (lvm.obs/1 on obs/<sensor>, one sample each), both, "
        "or node (the node's batches of each 1-ms flush in one lvm.obsnode/1 sample on obsnode/<host>-<pid>)",
    )
    r.add_argument(
        "--point-wire",
        choices=POINT_WIRES,
        help="how this node's fusion publishes points (default: the site's [zenoh] point_wire, else json): "
        "json (lvm.point/1 on point/<target>, one sample each), batch (lvm.pointbatch/1 on pointbatch/<target>, "
        "a target's points of one fusion step) or both",
    )
    r.add_argument("--print", action="store_true", help="print fused points on stdout")
    r.add_argument("--print-targets", help="with --print: only these targets, e.g. V")
    r.add_argument("--listen", help="override the site's zenoh listen endpoint")
    r.add_argument(
        "--connect",
        help="join this zenoh endpoint instead of listening (e.g. a fuse process "
        "next to an acquire process that listens)",
    )
    r.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    r.add_argument(
        "--record",
        metavar="DIR",
        help="also record this node's devices (as `lvmd record`) into DIR; SIGTERM and Ctrl-C close every file whole",
    )
    r.add_argument("--gzip", action="store_true", help="with --record: compress the device recordings")
    r.set_defaults(func=run, long_running=True)  # signals stop it (lvmd.cli.signals)


def run(args: argparse.Namespace) -> int:
    from lvmd.daemon import Daemon
    from lvmd.record import Recorder

    stop = stop_event()  # SIGTERM (systemd's stop) ends as cleanly as Ctrl-C
    bus = None
    if args.site_from_bus:
        if args.site:
            print("lvmd run: give --site FILE or --site-from-bus NAME, not both", file=sys.stderr)
            return 2
        site, bus = site_from_bus(args, stop)
        if site is None:
            return 0
    elif not args.site:
        print("lvmd run: --site FILE (or --site-from-bus NAME) is required", file=sys.stderr)
        return 2
    else:
        site = load_site(args.site)
        node = node_settings(args)
        if node is not None:
            site.zenoh = node
    if args.connect and bus is None:
        as_client(site.zenoh, args.connect)
    if args.listen:
        site.zenoh.listen = [args.listen]
    if args.obs_wire:
        site.zenoh.obs_wire = args.obs_wire
    if args.point_wire:
        site.zenoh.point_wire = args.point_wire
    journal_fields(site=site.name, role=args.role)
    if args.record and args.role == "fuse":
        print("lvmd run: --record records this node's devices; a --role fuse node has none", file=sys.stderr)
        return 2
    if args.record:
        out_dir(args.record, "--record")
    if bus is None:
        bus = open_bus(site.name, site.zenoh, stop)
        if bus is None:
            return 0
    targets = set(args.print_targets.split(",")) if args.print_targets else None

    def show(p):
        if targets is None or p.target in targets:
            print(format_point(p), flush=True)

    split = lambda v: {x for x in v.split(",") if x} if v else None  # noqa: E731
    devices = split(args.devices)
    rec = None
    try:
        if args.record:
            rec = Recorder(site, args.site, args.record, compress=args.gzip)
        daemon = Daemon(
            site,
            role=args.role,
            on_point=show if args.print else None,
            devices=devices,
            targets=split(args.targets),
            bus=bus,
            io_for=rec.io_for if rec else None,
        )
    except (OSError, ValueError) as e:
        if rec is not None:
            rec.close()
        bus.close()
        print(f"lvmd run: {e}", file=sys.stderr)
        return 2
    if rec is not None:
        rec.attach(daemon)
    daemon.start()
    print(
        f"lvmd run: site {site.name!r}, role {args.role}, {len(daemon.supervisors)} of {len(site.devices)} "
        f"device(s) here, fusion {'on' if daemon.fusion else 'off'}, zenoh {site.zenoh.listen or site.zenoh.connect}, "
        f"observations as {site.zenoh.obs_wire}, points as {site.zenoh.point_wire}; "
        "Ctrl-C stops",
        file=sys.stderr,
        flush=True,
    )
    try:
        stop.wait(args.duration)
    finally:
        daemon.stop()
        print(f"lvmd run: stopped; {_summary(daemon)}", file=sys.stderr, flush=True)
        if rec is not None:
            counts = rec.close()
            print(
                f"lvmd run: recording {args.record} closed; events per device: {json.dumps(counts)}",
                file=sys.stderr,
                flush=True,
            )
    return 0


def _summary(daemon) -> str:
    """What a node did, for its last line: how many observations its devices made and, with fusion, how many it read."""
    parts = [
        f"{sum(s.counters['observations'] for s in daemon.supervisors)} observation(s) from "
        f"{len(daemon.supervisors)} device(s)"
    ]
    if daemon.fusion is not None:
        parts.append(f"fusion read {daemon.fusion.counters['observations']} observation(s)")
    return ", ".join(parts)
