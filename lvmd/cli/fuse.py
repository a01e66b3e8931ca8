"""`lvmd fuse`: offline fusion, lvm.obs/1 JSONL on stdin to lvm.point/1 JSONL on stdout."""

from __future__ import annotations

import argparse
import sys

from lvmd.cli.args import Subparsers, positive_float
from lvmd.siteload import load_site


def add_parser(sub: Subparsers) -> None:
    f = sub.add_parser(
        "fuse",
        help="offline fusion: lvm.obs/1 JSONL on stdin -> lvm.point/1 JSONL on stdout",
        description="Group observations into epochs and fuse them with the live loop's code "
        "(DESIGN.md §9). Bad lines are reported on stderr with their line number "
        "and skipped; the exit status is 1 if any line was bad.",
    )
    f.add_argument("--site", required=True, help="site file")
    f.add_argument("--method", choices=["cooperative", "competitive"], default="cooperative")
    f.add_argument("--window", type=positive_float, help="epoch window in s (default: the site's epoch_window_s)")
    f.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lvmd.fusion.offline import fuse_stream

    site = load_site(args.site)
    try:
        bad = fuse_stream(site, sys.stdin, sys.stdout, method=args.method, window_s=args.window, errors=sys.stderr)
    except ValueError as e:
        print(f"lvmd fuse: {e}", file=sys.stderr)
        return 2
    return 1 if bad else 0
