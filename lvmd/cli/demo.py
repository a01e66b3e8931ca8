"""`lvmd demo`: a simulated site and the daemon in one command, printing the probe tip."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

from lvmd.cli.args import Subparsers, positive_float
from lvmd.cli.console import format_point
from lvmd.cli.signals import stop_event
from lvmd.errors import UsageError
from lvmd.model import FusedPoint
from lvmd.procs import stop_group
from lvmd.site import DEFAULT_ENDPOINT
from lvmd.siteload import load_site
from lvmd.view.service import DEFAULT_LISTEN, choose_token, parse_listen, serve_view


def add_parser(sub: Subparsers) -> None:
    d = sub.add_parser(
        "demo",
        help="simulated site + daemon in one command, printing the probe tip",
        description="Start `lvmd sim` and the daemon together and print the fused probe tip V.",
    )
    d.add_argument("--scenario", default="mscms1", help="scenario (default mscms1)")
    d.add_argument("--zenoh", default=DEFAULT_ENDPOINT, help=f"daemon endpoint (default {DEFAULT_ENDPOINT})")
    d.add_argument("--seed", type=int, default=7)
    d.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    d.add_argument(
        "--view",
        default=DEFAULT_LISTEN,
        metavar="HOST:PORT",
        help=f"serve `lvmd view` here (default {DEFAULT_LISTEN}; a free port if that one is taken)",
    )
    d.add_argument("--no-view", action="store_true", help="do not start the browser view")
    d.set_defaults(func=run, long_running=True)  # signals stop it (lvmd.cli.signals)


def _view_address(args: argparse.Namespace) -> tuple[str, int] | None:
    """--view HOST:PORT checked before anything starts (loopback only: `lvmd view --allow-remote`
    serves beyond this host); None with --no-view."""
    if args.no_view:
        return None
    host, port = parse_listen(args.view, "--view")
    choose_token(host, False, None, "--view")
    return host, port


def _start_view(address: tuple[str, int] | None, site):
    """`lvmd view` on its own client session to the daemon (None, None with --no-view)."""
    from lvmd.bus import Bus, client_settings

    if address is None:
        return None, None
    host, port = address
    try:
        view = serve_view(host, port, None, 30.0, 2.0)
    except UsageError:  # taken (another demo, a running view): any free port will do
        view = serve_view(host, 0, None, 30.0, 2.0)
    bus = Bus(site.name, client_settings(site.zenoh.listen[0]))
    view.follow(bus, site.name)
    print(f"lvmd demo: the site in a browser: {view.server.url}", flush=True)
    return view, bus


def run(args: argparse.Namespace) -> int:
    from lvmd.daemon import Daemon
    from sims import SCENARIOS

    if args.scenario not in SCENARIOS:
        raise UsageError(f"unknown scenario {args.scenario!r}; known: {', '.join(SCENARIOS)}")
    view_address = _view_address(args)
    directory = tempfile.mkdtemp(prefix="lvmd-demo-")
    site_path = os.path.join(directory, "site.toml")
    sim_cmd = [
        sys.executable,
        "-m",
        "lvmd.cli",
        "sim",
        "--scenario",
        args.scenario,
        "--site-out",
        site_path,
        "--dir",
        directory,
        "--zenoh",
        args.zenoh,
        "--seed",
        str(args.seed),
    ]
    stop = stop_event()  # from here on a signal stops the simulator and the daemon, then the demo
    sim = subprocess.Popen(sim_cmd, start_new_session=True)
    daemon = view = view_bus = None
    try:
        t_end = time.monotonic() + 10
        while not os.path.exists(site_path):
            if stop.wait(0.05):
                return 0
            if sim.poll() is not None or time.monotonic() > t_end:
                print("lvmd demo: the simulator did not start", file=sys.stderr)
                return 1
        site = load_site(site_path)
        print(
            f"lvmd demo: simulated {args.scenario} site in {directory}; daemon on {site.zenoh.listen[0]}; "
            "`lvmd watch` in another terminal sees the same points. Ctrl-C stops.",
            flush=True,
        )
        tips = {p.tip for p in site.probes.values()}
        print("Probe tips (book eq. 3.6)" if tips else "Fused points", "with U = 2·√tr Σ (book eq. 8.90):", flush=True)

        def show(p: FusedPoint) -> None:
            if not tips or p.target in tips:
                print(format_point(p), flush=True)

        daemon = Daemon(site, on_point=show)
        daemon.start()
        view, view_bus = _start_view(view_address, site)
        stop.wait(args.duration)
    finally:
        if view is not None:
            view.close()
        if view_bus is not None:
            view_bus.close()
        if daemon is not None:
            daemon.stop()
        stop_group(sim)
        print("lvmd demo: stopped", flush=True)
    return 0
