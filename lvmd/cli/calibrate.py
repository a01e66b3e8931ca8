"""`lvmd calibrate`: sensor poses from observations of rigid bodies at stations (docs/calibration.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lvmd.calibration.plan import IMPLEMENTED
from lvmd.cli.args import Subparsers, in_file, out_file, positive_float
from lvmd.errors import UsageError
from lvmd.siteload import load_site
from lvmd.tables import dump_site_toml


def add_parser(sub: Subparsers) -> None:
    c = sub.add_parser(
        "calibrate",
        help="calibrate the site's sensor poses from stations of a rigid body (seed 003; book §5.5)",
        description="Estimate the poses of the plan's sensors (and every station's body pose) in one "
        "adjustment of all observations of the bodies' targets; write the calibrated site file "
        "(position, rotation, pose_cov, calibration) and a JSON report (s0, global test, "
        "residuals, outliers). Observations from --obs (lvm.obs/1 JSONL, as `lvmd record` "
        "writes them) or --replay DIR (a recording, through its drivers). Methods: network "
        "(seed 003), mscms1-anchored, mscms1-free, mscms1-planar (book §5.5 procedures 1–3), cameras "
        "(book §5.6: single-marker self-calibration, 15 parameters per camera). --usbmon CAPTURE: the "
        "base stations of a Lighthouse capture, without a plan (docs/calibration.md).",
    )
    c.add_argument("--site", help="site file with the poses to start from (an installation drawing's)")
    c.add_argument("--plan", help="calibration plan (TOML, docs/calibration.md); not with --usbmon")
    src = c.add_mutually_exclusive_group(required=True)
    src.add_argument("--obs", metavar="FILE", help="lvm.obs/1 JSONL observations ('-' for stdin)")
    src.add_argument("--replay", metavar="DIR", help="a recording directory (its site.toml unless --site)")
    src.add_argument(
        "--usbmon",
        metavar="CAPTURE",
        help="a usbmon capture of Lighthouse receivers: every base station's pose, a station per interval "
        "in which the device is still, the datum the first one's body frame (no --plan, no --site)",
    )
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
    c.add_argument(
        "--method",
        choices=IMPLEMENTED,
        help="solve with this method instead of the plan's (the same data through every procedure, as "
        "book §5.5.4 did); mscms1-anchored also sets datum = 'fixed'",
    )
    c.add_argument("--site-out", required=True, help="where to write the calibrated site file")
    c.add_argument("--report", help="where to write the JSON report")
    c.set_defaults(func=run, long_running=lambda a: a.live)  # with --live, signals end the capture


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

    from lvmd.calibration.live import LiveSession
    from lvmd.cli.sessions import client_bus
    from lvmd.cli.signals import stop_event

    stop = stop_event()  # a signal ends the capture; the stations captured are solved
    if not args.site:
        raise UsageError("--live needs --site FILE (the running site, with the poses to start from)")
    site = load_site(args.site)
    daemon = None
    if args.connect or args.zenoh_config:  # join a running site
        bus = client_bus(args, site.name)
    else:  # run the site's devices here, as `lvmd run --role acquire` would
        from lvmd.daemon import Daemon

        daemon = Daemon(site, role="acquire")
        bus = daemon.bus
    session = LiveSession(
        site,
        plan,
        lambda line: print(f"lvmd calibrate: {line}", file=sys.stderr, flush=True),
        publish=lambda progress: bus.put_json(bus.keys.calibration, progress),  # lvmd view shows it
    )
    from lvmd.obsfeed import ObservationFeed

    sub = ObservationFeed(bus, session.on_observations, session.on_bad, plain_obs=not site.devices)
    if daemon is not None:
        daemon.start()
    where = "this node's devices" if daemon is not None else args.connect or "the bus"
    print(
        f"lvmd calibrate: live, the observations ({bus.keys.obsbatch('*')}, {bus.keys.obsnode('*')}, "
        f"{bus.keys.obs('*')}) of {where}, "
        f"{len(plan.stations)} station(s); Ctrl-C ends",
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


def _plan(args: argparse.Namespace):
    from dataclasses import replace

    from lvmd.calibration.plan import load_plan

    plan = load_plan(args.plan)
    if args.method:
        datum = "fixed" if args.method == "mscms1-anchored" else plan.datum
        plan = replace(plan, method=args.method, datum=datum)
    if plan.method not in IMPLEMENTED:
        raise UsageError(
            f"--plan {args.plan}: method {plan.method!r} is not implemented yet "
            f"(this version: {', '.join(IMPLEMENTED)})"
        )
    return plan


def _inputs(args: argparse.Namespace, plan):
    """(observations, bad lines, site) from --live, --replay or --obs."""
    if args.live:
        return _live(args, plan)
    if args.replay:
        from lvmd.record import replayed_observations

        if not Path(args.replay).is_dir():
            raise UsageError(f"--replay {args.replay}: not a recording directory")
        rec_site, observations = replayed_observations(args.replay)
        return observations, 0, load_site(args.site) if args.site else rec_site
    if not args.site:
        raise UsageError("--obs needs --site FILE (the poses to start from)")
    site = load_site(args.site)
    if args.obs != "-":
        in_file(args.obs, "--obs")
    observations, bad = _observations(args.obs, sys.stderr)
    return observations, bad, site


def _say(line: str) -> None:
    print(f"lvmd calibrate: {line}", file=sys.stderr, flush=True)


def _network(site, plan, observations):
    from lvmd.calibration.adjust import W_CRIT
    from lvmd.calibration.network import Network
    from lvmd.calibration.output import calibrated_site, report

    net = Network(site, plan, observations)
    _say(
        f"{len(net.assigned.obs)} observation(s) in {len(plan.stations)} station(s), "
        f"{len(net.layout.sensors)} sensor(s) to estimate, {len(net.held)} held; ignored {dict(net.assigned.ignored)}"
    )
    for sid, why in net.dropped_stations.items():
        _say(f"  station {sid} set aside: {why}")
    sol = net.solve(robust=plan.robust)
    rep = report(net, sol)
    if plan.robust:
        _say(
            f"data snooping: {rep['set_aside_rows']} observation row(s) set aside (|w| > {W_CRIT:.2f}), "
            "the network solved again without them (plan: robust = false keeps them)"
        )
    return rep, calibrated_site(net, sol)


def _mscms1(site, plan, observations):
    from lvmd.calibration.mscms1 import Mscms1
    from lvmd.calibration.output import mscms1_report, mscms1_site

    m = Mscms1(site, plan, observations)
    _say(
        f"{plan.method}: {len(m.assigned.obs)} observation(s) in {len(plan.stations)} station(s) averaged into "
        f"{len(m.means)} (node, station, device) means; {len(m.estimated)} node(s) to locate, {len(m.held)} held; "
        f"ignored {dict(m.assigned.ignored)}"
    )
    res = m.solve()
    for sid, why in sorted(res.rejected.items()):
        _say(f"  {sid} not localised: {why}")
    return mscms1_report(m, res), mscms1_site(m, res)


def _cameras(site, plan, observations):
    from lvmd.calibration.cameras import Cameras
    from lvmd.calibration.output import cameras_report, cameras_site

    cal = Cameras(site, plan, observations)
    _say(
        f"cameras: {len(cal.obs)} marker view(s) in {len(plan.stations) - len(cal.dropped_stations)} station(s), "
        f"{len(cal.layout.cameras)} camera(s) × 15 parameters; ignored {dict(cal.assigned.ignored)}"
    )
    sol = cal.solve()
    return cameras_report(cal, sol), cameras_site(cal, sol)


SOLVERS = {"network": _network, "cameras": _cameras}


def _what_the_tests_say(rep: dict) -> list[str]:
    """What a failed global test or a stop at the iteration limit means, in the operator's terms
    (issue 34 item 3: the documented MScMS-I session printed only "NOT converged", "FAILED")."""
    from lvmd.calibration.adjust import W_CRIT

    out = []
    test = rep["global_test"]
    # the test's own χ² (of all observations when data snooping set some aside), not the final one
    chi2 = test.get("chi2", rep["chi2"])
    s0 = (chi2 / test["dof"]) ** 0.5 if test.get("dof") else rep["s0"]
    if not test["passed"] and test["interval"][1] > 0 and chi2 > test["interval"][1]:
        out.append(
            f"the global test failed high: the residuals are {s0:.2f}× what the observations' stated σ "
            "predicts. Errors that σ does not cover: for ultrasound, late-cycle errors and reflections "
            "(book ch. 7; the simulators inject them unless --clean); for Lighthouse, the factory photodiode "
            "positions (docs/protocols/lighthouse.md); or a moved sensor or body; "
            f"{rep['outliers']} observation(s) flagged (|w| > {W_CRIT:.2f}). The poses are the adjustment's; "
            f"their pose_cov assumes the stated σ: read it as optimistic by about {s0:.1f}×."
        )
    elif not test["passed"]:
        out.append(
            f"the global test failed low (s0 = {s0:.2f}): the observations agree better than their "
            "stated σ says; the pose_cov is pessimistic by about that factor"
        )
    if not rep["converged"]:
        out.append(
            f"the adjustment stopped at its iteration limit ({rep['iterations']}) while χ² still fell: "
            "the poses are near, not at, the minimum (a network the data barely fix, such as coplanar "
            "nodes seen from one plane); add stations off that plane or hold a sensor"
        )
    return out


def _solved(plan, site, observations):
    """The plan's solver; a singular system that the solver did not name itself is still a clear
    error (exit 2), never an internal one."""
    import numpy as np

    from lvmd.calibration.adjust import Undetermined
    from lvmd.calibration.stations import CalibrationError

    try:
        return SOLVERS.get(plan.method, _mscms1)(site, plan, observations)
    except (Undetermined, np.linalg.LinAlgError) as e:
        raise CalibrationError(
            f"{plan.method}: the observations do not determine the calibration ({e}); add stations that "
            "each estimated sensor sees together with sensors already fixed, or start from better site-file poses"
        ) from None


def _from_capture(args: argparse.Namespace):
    """(plan, observations, bad lines, site) of `--usbmon` (lvmd.calibration.from_capture)."""
    from drivers.lighthouse_obs import decode_observations, site_document
    from lvmd.calibration.from_capture import plan_from_capture, start_site
    from lvmd.site import site_from_document

    if args.plan or args.site or args.method:
        raise UsageError("--usbmon makes its own plan and site: no --plan, --site or --method")
    capture = in_file(args.usbmon, "--usbmon")
    dec = decode_observations(capture)
    for e in dec.errors:
        _say(e)
    site = site_from_document(site_document(dec, capture), capture)
    plan = plan_from_capture(site, dec.observations, capture)
    _say(
        f"{capture}: {len(dec.observations)} observation(s) of {len(dec.stations)} base station(s); "
        f"{len(plan.stations)} still interval(s) of {plan.stations[0].body} as stations, the datum its first"
    )
    return plan, dec.observations, 0, start_site(site, plan, dec.observations)


def run(args: argparse.Namespace) -> int:
    out_file(args.site_out, "--site-out")
    if args.report:
        out_file(args.report, "--report")
    if args.usbmon:
        plan, observations, bad, site = _from_capture(args)
    else:
        if not args.plan:
            raise UsageError("--plan FILE is needed (only --usbmon makes its own)")
        in_file(args.plan, "--plan")
        plan = _plan(args)
        observations, bad, site = _inputs(args, plan)
    rep, doc = _solved(plan, site, observations)
    rep["bad_lines"] = bad
    Path(args.site_out).write_text(
        dump_site_toml(doc, f"Calibrated by `lvmd calibrate` ({plan.method}, datum {plan.datum}, s0 = {rep['s0']:.3f})")
    )
    if args.report:
        Path(args.report).write_text(json.dumps(rep, indent=1) + "\n")
    g = rep["guidance"]
    _say(f"{g['line']} (seed 003 eq. 8, t = {g['t']:g}; enough after station {g['determined_after_station']})")
    test = rep["global_test"]
    _say(
        f"{'converged' if rep['converged'] else 'NOT converged'} in {rep['iterations']} iteration(s); "
        f"s0 = {rep['s0']:.3f}, χ² = {rep['chi2']:.1f} for {rep['dof']} dof "
        f"(global test{' of all observations' if test.get('of') == 'all observations' else ''} "
        f"{'passed' if test['passed'] else 'FAILED'}), {rep['outliers']} outlier(s); {args.site_out}"
    )
    for sid, s in rep["sensors"].items():
        print(
            f"  {sid:<12} U(k=2) = {1000 * s['U_position_k2_m']:.2f} mm   m/dof = {s['m_per_dof']:.1f}", file=sys.stderr
        )
    for line in _what_the_tests_say(rep):
        _say(line)
    if rep.get("rejected"):
        missing = ", ".join(sorted(rep["rejected"]))
        _say(f"{len(rep['rejected'])} node(s) not localised (the procedure's necessary conditions): {missing}")
        return 1
    return 0 if rep["converged"] else 1
