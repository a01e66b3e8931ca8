"""`lvmd devices`: the devices of a site that are alive, with their last status."""

from __future__ import annotations

import argparse
import json
import time

from lvmd.cli.args import Subparsers, positive_float
from lvmd.cli.sessions import client_bus
from lvmd.site import DEFAULT_ENDPOINT


def add_parser(sub: Subparsers) -> None:
    v = sub.add_parser(
        "devices",
        help="list live devices of a site (liveliness + status)",
        description="List the devices whose liveliness token is up, with their last status.",
    )
    v.add_argument("--site", default="mscms1", help="site name (default mscms1)")
    v.add_argument("--connect", help=f"zenoh endpoint (default {DEFAULT_ENDPOINT})")
    v.add_argument("--wait", type=positive_float, default=1.5, help="seconds to collect status samples (default 1.5)")
    v.add_argument("--json", action="store_true")
    v.add_argument("--zenoh-config", metavar="FILE", help="a [zenoh] table (TLS, user, password_file) to join with")
    v.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lvmd.model import parse_json

    bus = client_bus(args, args.site)
    status: dict[str, dict] = {}

    def keep(k: str, p: bytes) -> None:
        doc = parse_json(p)  # size- and type-checked; a bad sample is logged
        if isinstance(doc, dict):
            status[k.rsplit("/", 1)[-1]] = doc

    sub = bus.subscribe(bus.keys.status("*"), keep)
    time.sleep(args.wait)
    live = bus.live_devices()
    sub.undeclare()
    bus.close()
    if args.json:
        print(json.dumps({"alive": live, "status": status}, indent=2))
        return 0
    if not live and not status:
        print(f"no devices of site {args.site!r} on {args.connect or DEFAULT_ENDPOINT}")
        return 1
    for dev in sorted(set(live) | set(status)):
        st = status.get(dev, {})
        state = "alive" if dev in live else "DOWN"
        print(
            f"{dev:<16} {state:<6} driver={st.get('driver', '?'):<8} rate={st.get('rate_hz', '?')} Hz  "
            f"transport={st.get('transport', '?')}  counters={st.get('counters', {})}"
        )
    return 0
