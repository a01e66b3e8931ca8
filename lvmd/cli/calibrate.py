"""`lvmd calibrate`: sensor poses from observations of rigid bodies at stations (docs/calibration.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lvmd.cli.args import Subparsers, in_file, out_file, positive_float
from lvmd.errors import UsageError
from lvmd.siteload import load_site
from lvmd.tables import dump_site_toml


def add_parser(sub: Subparsers) -> None:
    c = sub.add_parser(
        "calibrate",
        help="calibrate the site's sensor poses from stations of a rigid body (seed 003's network method)",
        description="Estimate the poses of the plan's sensors (and every station's body pose) in one "
        "adjustment of all observations of the bodies' targets; write the calibrated site file "
        "(position, rotation, pose_cov, calibration) and a JSON report (s0, global test, "
        "residuals, outliers). Observations from --obs (lvm.obs/1 JSONL, as `lvmd record` "
        "writes them) or --replay DIR (a recording, through its drivers).",
    )
    c.add_argument("--site", help="site file with the poses to start from (an installation drawing's)")
    c.add_argument("--plan", required=True, help="calibration plan (TOML, docs/calibration.md)")
    src = c.add_mutually_exclusive_group(required=True)
    src.add_argument("--obs", metavar="FILE", help="lvm.obs/1 JSONL observations ('-' for stdin)")
    src.add_argument("--replay", metavar="DIR", help="a recording directory (its site.toml unless --site)")
    src.add_argument(
        "--live",
        action="store_true",
        help="take the observations while the stations are made: from this node's devices (the site's "
        "drivers, run here), or with --connect from a running site's bus (needs --site)",
    )
    c.add_argument(
        "--connect", help="with --live: join this running site's zenoh endpoint instead of running the devices"
    )
    c.add_argument("--zenoh-config", metavar="FILE", help="with --live: a [zenoh] table (TLS, user) to join with")
    c.add_argument("--duration", type=positive_float, help="with --live: stop after this many seconds")
    c.add_argument("--site-out", required=True, help="where to write the calibrated site file")
    c.add_argument("--report", help="where to write the JSON report")
    c.set_defaults(func=run)


def _observations(path: str, errors):
    from lvmd.fusion.offline import parsed_lines

    out, bad = [], 0
    with open(path, encoding="utf-8") if path != "-" else sys.stdin as f:
        for lineno, obs in parsed_lines(f):
            if isinstance(obs, str):
                bad += 1
                print(f"line {lineno}: {obs}", file=errors)
            else:
                out.append(obs)
    return out, bad


def _live(args: argparse.Namespace, plan):
    import threading

    from lvmd.calibration.live import LiveSession
    from lvmd.cli.console import stop_on_signals
    from lvmd.cli.sessions import client_bus

    if not args.site:
        raise UsageError("--live needs --site FILE (the running site, with the poses to start from)")
    site = load_site(args.site)
    session = LiveSession(site, plan, lambda line: print(f"lvmd calibrate: {line}", file=sys.stderr, flush=True))
    daemon = None
    if args.connect or args.zenoh_config:  # join a running site
        bus = client_bus(args, site.name)
    else:  # run the site's devices here, as `lvmd run --role acquire` would
        from lvmd.daemon import Daemon

        daemon = Daemon(site, role="acquire")
        bus = daemon.bus
    sub = bus.subscribe(bus.keys.obs("*"), session.on_sample)
    if daemon is not None:
        daemon.start()
    stop = threading.Event()
    stop_on_signals(stop)
    where = "this node's devices" if daemon is not None else args.connect or "the bus"
    print(
        f"lvmd calibrate: live, {bus.keys.obs('*')} from {where}, {len(plan.stations)} station(s); Ctrl-C ends",
        file=sys.stderr,
        flush=True,
    )
    try:
        observations = session.run(stop, args.duration)
    finally:
        sub.undeclare()
        if daemon is not None:
            daemon.stop()
        else:
            bus.close()
    return observations, session.bad, site


def run(args: argparse.Namespace) -> int:
    from lvmd.calibration.network import Network
    from lvmd.calibration.output import calibrated_site, report
    from lvmd.calibration.plan import load_plan

    in_file(args.plan, "--plan")
    out_file(args.site_out, "--site-out")
    if args.report:
        out_file(args.report, "--report")
    plan = load_plan(args.plan)
    if plan.method != "network":
        raise UsageError(f"--plan {args.plan}: method {plan.method!r} is not implemented yet (this version: network)")
    bad = 0
    if args.live:
        observations, bad, site = _live(args, plan)
    elif args.replay:
        from lvmd.record import replayed_observations

        if not Path(args.replay).is_dir():
            raise UsageError(f"--replay {args.replay}: not a recording directory")
        rec_site, observations = replayed_observations(args.replay)
        site = load_site(args.site) if args.site else rec_site
    else:
        if not args.site:
            raise UsageError("--obs needs --site FILE (the poses to start from)")
        site = load_site(args.site)
        if args.obs != "-":
            in_file(args.obs, "--obs")
        observations, bad = _observations(args.obs, sys.stderr)
    net = Network(site, plan, observations)
    print(
        f"lvmd calibrate: {len(net.assigned.obs)} observation(s) in {len(plan.stations)} station(s), "
        f"{len(net.layout.sensors)} sensor(s) to estimate, {len(net.held)} held; ignored {dict(net.assigned.ignored)}",
        file=sys.stderr,
        flush=True,
    )
    sol = net.solve()
    rep = report(net, sol)
    rep["bad_lines"] = bad
    doc = calibrated_site(net, sol)
    Path(args.site_out).write_text(
        dump_site_toml(doc, f"Calibrated by `lvmd calibrate` ({plan.method}, datum {plan.datum}, s0 = {sol.s0:.3f})")
    )
    if args.report:
        Path(args.report).write_text(json.dumps(rep, indent=1) + "\n")
    print(
        f"lvmd calibrate: {rep['guidance']['line']} (seed 003 eq. 8, t = {rep['guidance']['t']:g}; "
        f"enough after station {rep['guidance']['determined_after_station']})",
        file=sys.stderr,
    )
    test = rep["global_test"]
    print(
        f"lvmd calibrate: {'converged' if sol.converged else 'NOT converged'} in {sol.iterations} iteration(s); "
        f"s0 = {sol.s0:.3f}, χ² = {sol.chi2:.1f} for {sol.dof} dof "
        f"(global test {'passed' if test['passed'] else 'FAILED'}), {rep['outliers']} outlier(s); {args.site_out}",
        file=sys.stderr,
    )
    for sid, s in rep["sensors"].items():
        print(
            f"  {sid:<12} U(k=2) = {1000 * s['U_position_k2_m']:.2f} mm   m/dof = {s['m_per_dof']:.1f}", file=sys.stderr
        )
    return 0 if sol.converged else 1
