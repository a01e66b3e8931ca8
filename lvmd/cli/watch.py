"""`lvmd watch`: print what arrives on the bus (points, observations, diagnostics, status, truth)."""

from __future__ import annotations

import argparse
import json
import sys
import threading
from typing import Any

from lvmd.cli.args import Subparsers, non_negative_float
from lvmd.cli.console import format_point
from lvmd.cli.sessions import client_bus
from lvmd.cli.signals import stop_event
from lvmd.errors import WireError
from lvmd.site import DEFAULT_ENDPOINT


def add_parser(sub: Subparsers) -> None:
    w = sub.add_parser(
        "watch",
        help="print points (or obs, diag, status, truth) from the bus",
        description="Subscribe to a running site and print what arrives.",
    )
    w.add_argument("--site", help="site name (default: every site)")
    w.add_argument("--connect", help=f"zenoh endpoint to join (default {DEFAULT_ENDPOINT})")
    w.add_argument(
        "--what",
        choices=["points", "obs", "diag", "status", "truth"],
        default="points",
        help="obs: every observation as an lvm.obs/1 line, from batches (lvm.obsbatch/1) and single samples alike",
    )
    w.add_argument("--json", action="store_true", help="print the raw JSON samples")
    w.add_argument("--last", action="store_true", help="with points: first print each target's newest point")
    w.add_argument("--zenoh-config", metavar="FILE", help="a [zenoh] table (TLS, user, password_file) to join with")
    w.add_argument(
        "--duration",
        type=non_negative_float,
        help="stop after this many seconds (0: with --last, print the newest points and exit)",
    )
    w.set_defaults(func=run, long_running=True)  # signals stop it (lvmd.cli.signals)


def run(args: argparse.Namespace) -> int:
    from lvmd.model import FusedPoint, Observation
    from lvmd.obsfeed import ObservationFeed
    from lvmd.pointbatch import PointFeed, decode_point_sample
    from lvmd.sequence import GapTracker, stream_of

    stop = stop_event()
    bus = client_bus(args, args.site or "*")
    key = {"points": "point", "obs": "obs", "diag": "diag", "status": "status", "truth": "truth"}[args.what]
    expr = f"lvm/@v1/{args.site or '*'}/{key}/" + ("**" if key == "diag" else "*")
    lock = threading.Lock()

    def gap(event: str, fields: dict) -> None:
        print(f"lvmd watch: {event}: {fields['error']}", file=sys.stderr, flush=True)

    gaps = GapTracker(gap)

    def show_obs(observations: list[Observation]) -> None:
        with lock:
            for o in observations:
                gaps.see(f"{o.site}/{stream_of(o)}", o.seq)
                print(o.to_json(), flush=True)  # lvm.obs/1 lines, whether the sample was a batch or not

    def bad_sample(e: WireError) -> None:
        print(f"lvmd watch: {e}", file=sys.stderr, flush=True)

    def show(k: str, payload: bytes) -> None:
        with lock:
            print(payload.decode("utf-8", "replace"), flush=True)

    def show_points(points: list[dict]) -> None:
        with lock:
            for d in points:  # lvm.point/1 lines, whether the sample was a batch or not
                if args.json:
                    print(json.dumps(d, separators=(",", ":")), flush=True)
                    continue
                try:
                    print(format_point(FusedPoint.from_dict(d)), flush=True)
                except WireError as e:
                    print(f"lvmd watch: {d.get('target')}: {e}", file=sys.stderr, flush=True)

    sub: ObservationFeed | PointFeed | Any
    if key == "obs":
        sub = ObservationFeed(bus, show_obs, bad_sample)
    elif key == "point":
        sub = PointFeed(bus, show_points, bad_sample)
    else:
        sub = bus.subscribe(expr, show)
    if args.last and key == "point":
        for k, payload in bus.get(expr, timeout_s=1.0):  # the fusion nodes' newest point per target
            try:
                show_points(decode_point_sample(k, payload))
            except WireError as e:
                bad_sample(e)
    print(f"lvmd watch: {expr} on {args.connect or DEFAULT_ENDPOINT}; Ctrl-C stops", file=sys.stderr, flush=True)
    stop.wait(args.duration)
    sub.undeclare()
    bus.close()
    if key == "obs":
        gaps.flush()
        lost = {s: v["missing"] for s, v in gaps.summary().items() if v["missing"]}
        print(
            f"lvmd watch: {sum(v['received'] for v in gaps.summary().values())} observation(s); "
            f"missing per stream: {lost or 'none'}",
            file=sys.stderr,
            flush=True,
        )
    else:
        print("lvmd watch: stopped", file=sys.stderr, flush=True)
    return 0
