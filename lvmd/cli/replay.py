"""`lvmd replay`: feed a recording through the drivers and fusion again."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from lvmd.cli.args import Subparsers, out_file
from lvmd.errors import UsageError


def add_parser(sub: Subparsers) -> None:
    rp = sub.add_parser(
        "replay",
        help="feed a recording through the drivers and fusion again",
        description="Replay DIR (from `lvmd record`) through the same drivers, device clocks and "
        "fusion; publish observations and points as live and write lvm.point/1 "
        "lines. --pace fast (default) is deterministic: the same recording always "
        "gives the same points.",
    )
    rp.add_argument("dir", metavar="DIR", nargs="?", help="recording directory (or --usbmon CAPTURE)")
    rp.add_argument(
        "--usbmon",
        metavar="CAPTURE",
        help="replay a Linux usbmon capture (pcap, gzipped or not) of Lighthouse receivers instead",
    )
    rp.add_argument("--obs-out", metavar="FILE", help="with --usbmon: write the lvm.obs/1 lines here")
    rp.add_argument("--site-out", metavar="FILE", help="with --usbmon: write the site file the capture implies")
    rp.add_argument("--pace", choices=["fast", "recorded"], default="fast")
    rp.add_argument("--points-out", metavar="FILE", help="write the lvm.point/1 lines here")
    rp.add_argument("--method", choices=["cooperative", "competitive"], default="cooperative")
    rp.add_argument("--listen", help="override the recorded site's zenoh listen endpoint")
    rp.add_argument("--no-publish", action="store_true", help="do not open zenoh; only write --points-out")
    rp.add_argument(
        "--salvage",
        action="store_true",
        help="replay a recording that was cut short (a killed writer) up to the cut, instead of refusing it",
    )
    rp.set_defaults(func=run, long_running=True)  # signals stop it (lvmd.cli.signals)


def run(args: argparse.Namespace) -> int:
    from lvmd.bus import Bus
    from lvmd.cli.signals import stop_event
    from lvmd.record import SITE_FILE, replay
    from lvmd.siteload import load_site as _load

    stop = stop_event()
    bus = None
    if args.usbmon is not None:
        if args.dir is not None:
            raise UsageError("give a recording directory or --usbmon CAPTURE, not both")
        from lvmd.cli import replay_usbmon

        return replay_usbmon.run(args, stop)
    if args.dir is None:
        raise UsageError("a recording directory (from `lvmd record`) or --usbmon CAPTURE is needed")
    if args.obs_out or args.site_out:
        raise UsageError("--obs-out and --site-out go with --usbmon")
    if not Path(args.dir).is_dir():
        raise UsageError(f"{args.dir}: not a recording directory (no such directory)")
    if args.points_out:
        out_file(args.points_out, "--points-out")
    if not args.no_publish:
        site = _load(os.path.join(args.dir, SITE_FILE))
        if args.listen:
            site.zenoh.listen = [args.listen]
        bus = Bus(site.name, site.zenoh)
    out = open(args.points_out, "w", encoding="utf-8") if args.points_out else None  # noqa: SIM115 - closed below
    try:
        summary = replay(
            args.dir,
            pace=args.pace,
            points_out=out,
            bus=bus,
            method=args.method,
            errors=sys.stderr,
            salvage=args.salvage,
            cancel=stop,
        )
    except (OSError, ValueError) as e:
        print(f"lvmd replay: {e}", file=sys.stderr)
        return 2
    finally:
        if out is not None:
            out.close()
        if bus is not None:
            bus.close()
    print(
        f"lvmd replay: {'stopped; ' if summary['stopped'] else ''}{summary['points']} point(s); "
        + ", ".join(f"{d}: {v['observations']} obs" for d, v in summary["devices"].items()),
        file=sys.stderr,
    )
    return 0
