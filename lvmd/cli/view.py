"""`lvmd view`: the site live in a browser (issue 14; docs/view.md)."""

from __future__ import annotations

import argparse
import os
import sys
import time

from lvmd.cli.args import Subparsers, positive_float
from lvmd.cli.signals import stop_event
from lvmd.errors import UsageError
from lvmd.site import DEFAULT_ENDPOINT
from lvmd.view.service import DEFAULT_LISTEN


def add_parser(sub: Subparsers) -> None:
    v = sub.add_parser(
        "view",
        help="serve the site live to a browser: 3D scene, tip, devices, diagnostics",
        description="Subscribe to a running site and serve one read-only page: sensors with their fields "
        "of view, points with covariance ellipsoids, the tip's numbers, the device table, the diagnostics "
        "feed and the live calibration's progress. Bound to loopback unless --allow-remote.",
    )
    v.add_argument("--site", help="site name (default: the site that answers on the bus)")
    v.add_argument("--connect", help=f"zenoh endpoint to join (default {DEFAULT_ENDPOINT})")
    v.add_argument("--zenoh-config", metavar="FILE", help="a [zenoh] table (TLS, user, password_file) to join with")
    v.add_argument("--listen", default=DEFAULT_LISTEN, help=f"HOST:PORT to serve on (default {DEFAULT_LISTEN})")
    v.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a --listen address that is not loopback (a token is then required)",
    )
    v.add_argument(
        "--token-file",
        metavar="FILE",
        help="the token viewers give (?token=...); default: $LVMD_VIEW_TOKEN, or with --allow-remote a random one",
    )
    v.add_argument("--rate-hz", type=positive_float, default=30.0, help="frames to the page per second (default 30)")
    v.add_argument("--k", type=positive_float, default=2.0, help="the ellipsoids' coverage factor (default 2)")
    v.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    v.set_defaults(func=run, long_running=True)  # signals stop it (lvmd.cli.signals)


def _token(args: argparse.Namespace) -> str | None:
    if args.token_file:
        try:
            with open(args.token_file, encoding="utf-8") as f:
                token = f.read().strip()
        except OSError as e:
            raise UsageError(f"--token-file {args.token_file}: {e.strerror}") from None
        if not token:
            raise UsageError(f"--token-file {args.token_file}: empty")
        return token
    return os.environ.get("LVMD_VIEW_TOKEN") or None


def run(args: argparse.Namespace) -> int:
    from lvmd.cli.sessions import client_bus
    from lvmd.view.feeds import discover_site
    from lvmd.view.service import choose_token, parse_listen, serve_view

    host, port = parse_listen(args.listen)
    token = choose_token(host, args.allow_remote, _token(args))
    stop = stop_event()
    view = serve_view(host, port, token, args.rate_hz, args.k)
    bus = None
    try:
        print(f"lvmd view: {view.server.url} (Ctrl-C stops)", flush=True)
        bus = client_bus(args, args.site or "*")

        def say(message: str) -> None:
            view.state.set_waiting(message)
            print(f"lvmd view: {message}", file=sys.stderr, flush=True)

        t_end = time.monotonic() + args.duration if args.duration else None
        site = args.site or discover_site(bus, stop, say, t_end)
        if site is not None:
            view.follow(bus, site)
            print(f"lvmd view: following site {site}", flush=True)
            stop.wait(None if t_end is None else max(0.0, t_end - time.monotonic()))
        elif not stop.is_set():
            print("lvmd view: no site answered within --duration", file=sys.stderr, flush=True)
    finally:
        view.close()
        if bus is not None:
            bus.close()
    print("lvmd view: stopped", flush=True)
    return 0
