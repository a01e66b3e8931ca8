"""`lvmd record`: run a site and record every device's bytes and observations."""

from __future__ import annotations

import argparse
import json
import sys

from lvmd.cli.args import Subparsers, key_values, out_dir, positive_float
from lvmd.cli.signals import stop_event
from lvmd.siteload import load_site


def add_parser(sub: Subparsers) -> None:
    rc = sub.add_parser(
        "record",
        help="run a site and record every device's bytes and observations",
        description="Run the daemon like `lvmd run` and write, per device, every byte (CAN frame, "
        "HID report) in both directions with host time stamps (lvm.rec/2, "
        "docs/recording.md), plus observations.jsonl and the site file, into DIR.",
    )
    rc.add_argument("--site", required=True, help="site file")
    rc.add_argument("--out", required=True, help="recording directory (created)")
    rc.add_argument("--duration", type=positive_float, help="stop after this many seconds (default: until Ctrl-C)")
    rc.add_argument("--gzip", action="store_true", help="compress the device recordings (.rec.jsonl.gz)")
    rc.add_argument(
        "--provenance",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="say where the recording comes from in every header (repeatable), e.g. scenario=mscms1 seed=11",
    )
    rc.set_defaults(func=run, long_running=True)  # signals stop it (lvmd.cli.signals)


def run(args: argparse.Namespace) -> int:
    from lvmd.record import record

    provenance = key_values(args.provenance, "--provenance")
    load_site(args.site)  # every site error before the directory is made
    out_dir(args.out, "--out")
    stop = stop_event()
    print(
        f"lvmd record: {args.site} -> {args.out}; " + (f"{args.duration} s" if args.duration else "Ctrl-C stops"),
        file=sys.stderr,
        flush=True,
    )
    counts = record(args.site, args.out, args.duration, stop, compress=args.gzip, provenance=provenance)
    print(f"lvmd record: done; events per device: {json.dumps(counts)}", file=sys.stderr)
    return 0
