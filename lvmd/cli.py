"""`lvmd …`: the command line (README.md lists every verb)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from datetime import datetime
from pathlib import Path

from lvmd import __version__
from lvmd.errors import BusError, LvmdError, SiteError, UsageError, WireError
from lvmd.procs import stop_group
from lvmd.site import DEFAULT_ENDPOINT, dump_site_toml
from lvmd.siteload import load_site

log = logging.getLogger("lvmd")


def _number(text: str, kind: type, ok, expected: str):
    """An argparse value of `kind` (float or int) for which `ok(value)` holds, else a clear error."""
    try:
        v = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if not ok(v):
        raise argparse.ArgumentTypeError(f"{text!r}: expected {expected}")
    return v


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (durations, windows, waits)."""
    return _number(text, float, lambda v: 0 < v < float("inf"), "a number > 0")


def non_negative_float(text: str) -> float:
    """argparse type: a finite number ≥ 0."""
    return _number(text, float, lambda v: 0 <= v < float("inf"), "a number ≥ 0")


def positive_int(text: str) -> int:
    """argparse type: an integer ≥ 1 (repetitions, counts, processes)."""
    return _number(text, int, lambda v: v >= 1, "an integer ≥ 1")


def out_dir(path: str, flag: str) -> str:
    """A directory to write into, made if missing; a file in its place is a UsageError."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{flag} {path}: exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag} {path}: cannot create the directory: {e.strerror}") from None
    return path


def out_file(path: str, flag: str) -> str:
    """A file to write: its directory must exist and it must not be a directory."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{flag} {path}: is a directory")
    if not p.parent.is_dir():
        raise UsageError(f"{flag} {path}: directory {str(p.parent)!r} does not exist")
    return path


def in_file(path: str, flag: str) -> str:
    """A file to read: it must exist and be a regular file."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{flag} {path}: no such file")
    if p.is_dir():
        raise UsageError(f"{flag} {path}: is a directory, not a file")
    return path


def _setup_logging(verbose: int, target: str = "auto") -> None:
    """stderr, or journald with structured fields (lvmd.service) under systemd or with --log journal."""
    from lvmd import service

    level = max(logging.WARNING - 10 * verbose, logging.DEBUG)
    if service.journal_wanted(target):
        logging.basicConfig(level=level, handlers=[service.JournalHandler(os.environ.get("SYSLOG_IDENTIFIER", "lvmd"))])
    else:
        logging.basicConfig(
            level=level,
            stream=sys.stderr,
            format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
            datefmt="%H:%M:%S",
        )
    # python-can's socketcand client warns on every frame split across two TCP reads (normal)
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def format_point(p, truth=None) -> str:
    """One terminal line for a fused point: mm, U(k=2) = 2√tr Σ (book eq. 8.90), sensors, verdict."""
    ts = datetime.fromtimestamp(p.t_ns / 1e9).strftime("%H:%M:%S.%f")[:-3]
    if p.x is None:
        failed = ", ".join(f"{c.name}" for c in p.checks if not c.passed)
        return f"{ts}  {p.target:<3} no point            {p.n_obs:2d} obs  {p.verdict.upper()} ({failed})"
    x = p.x * 1000
    U = p.expanded_uncertainty() * 1000
    failed = [c.name for c in p.checks if not c.passed and "warning only" not in c.detail]
    warned = [c.name for c in p.checks if not c.passed and "warning only" in c.detail]
    line = (
        f"{ts}  {p.target:<3} x={x[0]:8.1f} y={x[1]:8.1f} z={x[2]:8.1f} mm  U(k=2)={U:5.1f} mm  "
        f"{len(p.sensors):2d} sensors {p.n_obs:2d} obs  {p.verdict.upper()}"
    )
    if failed:
        line += f" ({', '.join(failed)})"
    if warned:
        line += f" [warning: {', '.join(warned)}]"
    return line


# --- run ----------------------------------------------------------------------------------------
def _node_settings(args):
    """This node's zenoh settings from --zenoh-config FILE (a [zenoh] table), or None."""
    from lvmd.site import load_zenoh_file

    return load_zenoh_file(args.zenoh_config) if getattr(args, "zenoh_config", None) else None


def _as_client(zen, endpoint: str) -> None:
    """Join `endpoint` as a zenoh client instead of listening: as a peer a node expects to reach the
    other peers directly, which fails across hosts and namespaces (measured in tests/test_netns.py)."""
    zen.mode, zen.connect, zen.listen = "client", [endpoint], []


BUS_RETRY_S = 1.0


def _open_bus(site: str, zen, stop: threading.Event):
    """The node's zenoh session. A client whose router is not up yet (or restarting) waits for it,
    retrying every second, instead of exiting: nodes may start in any order. None if stopped."""
    from lvmd.bus import Bus
    from lvmd.errors import BusError

    said = False
    while True:
        try:
            return Bus(site, zen)
        except BusError as e:
            if zen.mode != "client":
                raise
            if not said:
                log.warning("%s; retrying every %.0f s", e, BUS_RETRY_S)
                said = True
        if stop.wait(BUS_RETRY_S):
            return None


def _site_from_bus(args, stop: threading.Event):
    """`--site-from-bus NAME`: the site served on the config queryable, joined with this node's
    own [zenoh] settings (from --zenoh-config FILE and --connect); retried until --wait-config runs out."""
    from lvmd.site import MAX_SITE_BYTES, ZenohSettings
    from lvmd.siteload import site_from_document

    zen = _node_settings(args) or ZenohSettings(mode="client", listen=[], connect=[])
    if args.connect:
        _as_client(zen, args.connect)
    bus = _open_bus(args.site_from_bus, zen, stop)
    if bus is None:
        return None, None  # stopped (SIGTERM) before the bus could be joined
    deadline = time.monotonic() + args.wait_config
    while True:
        docs = bus.get_json(bus.keys.config, timeout_s=2.0, max_bytes=MAX_SITE_BYTES)
        if docs or time.monotonic() > deadline or stop.is_set():
            break
        log.info("waiting for the site config on %s (%s)", bus.keys.config, zen.connect or zen.listen)
        stop.wait(0.5)
    if not docs and stop.is_set():
        bus.close()
        return None, None
    if not docs:
        bus.close()
        raise SiteError(
            f"bus:{args.site_from_bus}", "(config)", f"no node answered {bus.keys.config} within {args.wait_config:g} s"
        )
    if any(d != docs[0] for d in docs[1:]):
        log.warning("%d nodes answered %s with different site documents; using the first", len(docs), bus.keys.config)
    site = site_from_document(docs[0], f"bus:{bus.keys.config}")
    site.zenoh = zen
    log.info(
        "site %s from %s: %d sensor(s), %d device(s)", site.name, bus.keys.config, len(site.sensors), len(site.devices)
    )
    return site, bus


def cmd_run(args) -> int:
    from lvmd.daemon import Daemon
    from lvmd.record import Recorder

    stop = threading.Event()
    _stop_on_signals(stop)  # SIGTERM (systemd's stop) ends as cleanly as Ctrl-C
    bus = None
    if args.site_from_bus:
        if args.site:
            print("lvmd run: give --site FILE or --site-from-bus NAME, not both", file=sys.stderr)
            return 2
        site, bus = _site_from_bus(args, stop)
        if site is None:
            return 0
    elif not args.site:
        print("lvmd run: --site FILE (or --site-from-bus NAME) is required", file=sys.stderr)
        return 2
    else:
        site = load_site(args.site)
        node = _node_settings(args)
        if node is not None:
            site.zenoh = node
    if args.connect and bus is None:
        _as_client(site.zenoh, args.connect)
    if args.listen:
        site.zenoh.listen = [args.listen]
    _journal_fields(site=site.name, role=args.role)
    if args.record and args.role == "fuse":
        print("lvmd run: --record records this node's devices; a --role fuse node has none", file=sys.stderr)
        return 2
    if args.record:
        out_dir(args.record, "--record")
    if bus is None:
        bus = _open_bus(site.name, site.zenoh, stop)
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
        f"device(s) here, fusion {'on' if daemon.fusion else 'off'}, zenoh {site.zenoh.listen or site.zenoh.connect}; "
        "Ctrl-C stops",
        file=sys.stderr,
        flush=True,
    )
    try:
        stop.wait(args.duration)
    finally:
        daemon.stop()
        if rec is not None:
            counts = rec.close()
            print(
                f"lvmd run: recording {args.record} closed; events per device: {json.dumps(counts)}",
                file=sys.stderr,
                flush=True,
            )
    return 0


def _journal_fields(**fields: str) -> None:
    """Add fields (LVMD_SITE, LVMD_ROLE) to every journald entry from now on."""
    from lvmd.service import JournalHandler

    for h in logging.getLogger().handlers:
        if isinstance(h, JournalHandler):
            h.set_fields(**fields)


# --- sim ----------------------------------------------------------------------------------------
def _parse_unplug(specs: list[str]) -> list[tuple[str, float, float]]:
    out = []
    for s in specs:
        try:
            dev, at, dur = s.split(":")
            out.append((dev, float(at), float(dur)))
        except ValueError:
            raise UsageError(f"--unplug {s!r}: expected DEVICE:AT_S:FOR_S, e.g. cricket-A:5:2") from None
    return out


def cmd_sim(args) -> int:
    from lvmd.bus import client_settings
    from lvmd.site import parse_site
    from lvmd.siteload import check_devices
    from sims import SCENARIOS
    from sims.scenarios import build

    if args.scenario not in SCENARIOS:
        print(f"lvmd sim: unknown scenario {args.scenario!r}; known: {', '.join(SCENARIOS)}", file=sys.stderr)
        return 2
    out_file(args.site_out, "--site-out")
    directory = out_dir(args.dir, "--dir") if args.dir else tempfile.mkdtemp(prefix="lvmd-sim-")
    os.makedirs(directory, exist_ok=True)
    if args.scenario == "design" and not args.site_in:
        print("lvmd sim: --scenario design needs --site-in FILE (from `lvmd design --site-out`)", file=sys.stderr)
        return 2
    sc = build(
        args.scenario,
        directory,
        args.zenoh,
        seed=args.seed,
        clean=args.clean,
        site_in=args.site_in,
        unplug=_parse_unplug(args.unplug),
    )
    doc = sc.site
    check_devices(parse_site(doc, "<generated>"))  # the simulator never writes a site the daemon would refuse
    tmp = args.site_out + ".tmp"
    Path(tmp).write_text(
        dump_site_toml(
            doc,
            f"Site written by `lvmd sim --scenario {args.scenario}`"
            f" (seed {args.seed}) at {datetime.now().isoformat(timespec='seconds')}",
        )
    )
    os.replace(tmp, args.site_out)
    # ground truth goes to the daemon's endpoint; --zenoh-config gives a secured site's `sim` user
    zen = _node_settings(args) or client_settings(args.zenoh)
    stop = threading.Event()
    _stop_on_signals(stop)
    bus = _open_bus(doc["site"]["name"], zen, stop)  # a client waits for its router, like lvmd run
    if bus is None:
        return 0
    sc.runner.bus = bus
    print(
        f"lvmd sim: scenario {args.scenario}, devices at {', '.join(sc.transports.values())}; "
        f"site file {args.site_out}",
        file=sys.stderr,
        flush=True,
    )
    try:
        sc.runner.run(stop, duration_s=args.duration, site=doc["site"]["name"])
    finally:
        bus.close()
        print(f"lvmd sim: stopped; {json.dumps(sc.runner.stats)}", file=sys.stderr, flush=True)
    return 0


# --- demo ---------------------------------------------------------------------------------------
def cmd_demo(args) -> int:
    from lvmd.daemon import Daemon
    from sims import SCENARIOS

    if args.scenario not in SCENARIOS:
        raise UsageError(f"unknown scenario {args.scenario!r}; known: {', '.join(SCENARIOS)}")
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
    sim = subprocess.Popen(sim_cmd, start_new_session=True)
    stop = threading.Event()
    _stop_on_signals(stop)
    daemon = None
    try:
        t_end = time.monotonic() + 10
        while not os.path.exists(site_path):
            if sim.poll() is not None or time.monotonic() > t_end:
                print("lvmd demo: the simulator did not start", file=sys.stderr)
                return 1
            time.sleep(0.05)
        site = load_site(site_path)
        print(
            f"lvmd demo: simulated {args.scenario} site in {directory}; daemon on {site.zenoh.listen[0]}; "
            "`lvmd watch` in another terminal sees the same points. Ctrl-C stops.",
            flush=True,
        )
        tips = {p.tip for p in site.probes.values()}
        print("Probe tips (book eq. 3.6)" if tips else "Fused points", "with U = 2·√tr Σ (book eq. 8.90):", flush=True)
        daemon = Daemon(site, on_point=lambda p: (not tips or p.target in tips) and print(format_point(p), flush=True))
        daemon.start()
        stop.wait(args.duration)
    finally:
        if daemon is not None:
            daemon.stop()
        stop_group(sim)
        print("lvmd demo: stopped", flush=True)
    return 0


# --- watch / devices ----------------------------------------------------------------------------
def _client_bus(args, site: str):
    """A tool's session: --zenoh-config FILE (credentials, TLS) and/or --connect EP."""
    from lvmd.bus import Bus, client_settings

    zen = _node_settings(args)
    if zen is None:
        zen = client_settings(args.connect)
    elif args.connect:
        _as_client(zen, args.connect)
    return Bus(site, zen)


def cmd_watch(args) -> int:
    from lvmd.model import FusedPoint, Observation
    from lvmd.sequence import GapTracker, stream_of

    bus = _client_bus(args, args.site or "*")
    stop = threading.Event()
    _stop_on_signals(stop)
    key = {"points": "point", "obs": "obs", "diag": "diag", "status": "status", "truth": "truth"}[args.what]
    expr = f"lvm/@v1/{args.site or '*'}/{key}/" + ("**" if key == "diag" else "*")
    lock = threading.Lock()

    def gap(event: str, fields: dict) -> None:
        print(f"lvmd watch: {event}: {fields['error']}", file=sys.stderr, flush=True)

    gaps = GapTracker(gap)

    def show(k: str, payload: bytes) -> None:
        with lock:
            if key == "obs":
                try:
                    o = Observation.from_json(payload)
                    gaps.see(f"{o.site}/{stream_of(o)}", o.seq)
                except WireError as e:
                    print(f"{k}: {e}", file=sys.stderr, flush=True)
            if args.json or key != "point":
                print(payload.decode("utf-8", "replace"), flush=True)
                return
            try:
                print(format_point(FusedPoint.from_json(payload)), flush=True)
            except WireError as e:
                print(f"{k}: {e}", file=sys.stderr, flush=True)

    sub = bus.subscribe(expr, show)
    if args.last and key == "point":
        for k, payload in bus.get(expr, timeout_s=1.0):  # the fusion nodes' newest point per target
            show(k, payload)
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
    return 0


def cmd_devices(args) -> int:
    from lvmd.model import parse_json

    bus = _client_bus(args, args.site)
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


# --- fuse ---------------------------------------------------------------------------------------
def cmd_fuse(args) -> int:
    from lvmd.fusion.offline import fuse_stream

    site = load_site(args.site)
    try:
        bad = fuse_stream(site, sys.stdin, sys.stdout, method=args.method, window_s=args.window, errors=sys.stderr)
    except ValueError as e:
        print(f"lvmd fuse: {e}", file=sys.stderr)
        return 2
    return 1 if bad else 0


# --- record / replay ----------------------------------------------------------------------------
def cmd_record(args) -> int:
    from lvmd.record import record

    load_site(args.site)  # every site error before the directory is made
    out_dir(args.out, "--out")
    stop = threading.Event()
    _stop_on_signals(stop)
    print(
        f"lvmd record: {args.site} -> {args.out}; " + (f"{args.duration} s" if args.duration else "Ctrl-C stops"),
        file=sys.stderr,
        flush=True,
    )
    counts = record(args.site, args.out, args.duration, stop, compress=args.gzip)
    print(f"lvmd record: done; events per device: {json.dumps(counts)}", file=sys.stderr)
    return 0


def cmd_replay(args) -> int:
    from lvmd.bus import Bus
    from lvmd.record import SITE_FILE, replay
    from lvmd.siteload import load_site as _load

    bus = None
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
        f"lvmd replay: {summary['points']} point(s); "
        + ", ".join(f"{d}: {v['observations']} obs" for d, v in summary["devices"].items()),
        file=sys.stderr,
    )
    return 0


def cmd_sigma(args) -> int:
    from lvmd.diagnostics.sigma_estimate import estimate

    site = load_site(args.site)
    in_file(args.reference, "--reference")
    if args.out:
        out_file(args.out, "--out")
    with open(args.reference, encoding="utf-8") as ref:
        art = estimate(site, sys.stdin, ref, max_dt_s=args.max_dt, errors=sys.stderr)
    art["provenance"] = {"reference": os.path.abspath(args.reference), "site_file": os.path.abspath(args.site)}
    text = json.dumps(art, indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    print(f"{'sensor':<12} {'comp':<6} {'M':>6} {'mean':>12} {'sigma_hat':>12} {'GOF p':>7}", file=sys.stderr)
    for sid, comps in art["sensors"].items():
        for c, st in comps.items():
            p = "-" if st["gof_p"] is None else f"{st['gof_p']:.3f}"
            print(f"{sid:<12} {c:<6} {st['n']:>6} {st['mean']:>12.4g} {st['sigma_hat']:>12.4g} {p:>7}", file=sys.stderr)
    print(f"skipped: {json.dumps(art['skipped'])}", file=sys.stderr)
    return 0 if art["sensors"] else 1


def cmd_design(args) -> int:
    from lvmd.design.run import load_spec, parse_requirements, preset, run_study, select

    if bool(args.spec) == bool(args.preset):
        print("lvmd design: give exactly one of --spec FILE or --preset NAME", file=sys.stderr)
        return 2
    if args.spec:
        in_file(args.spec, "--spec")
    out_dir(args.out, "--out")
    try:
        study = load_spec(args.spec) if args.spec else preset(args.preset)
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"--spec {args.spec}: not valid TOML: {e}") from None
    except (OSError, ValueError) as e:
        print(f"lvmd design: {e}", file=sys.stderr)
        return 2
    if args.analytic:
        study.mode = "analytic"
    for name in ("reps", "points", "min_devices", "seed", "weighting"):
        if getattr(args, name) is not None:
            setattr(study, name, getattr(args, name))
    only = None
    if args.only:
        try:
            only = {int(x) for x in args.only.split(",") if x.strip()}
        except ValueError:
            print(f"lvmd design: --only {args.only!r}: expected configuration numbers, e.g. 1,13,33", file=sys.stderr)
            return 2
    try:
        reqs = parse_requirements(args.require) if args.require else []
        results = run_study(study, args.out, only=only, workers=args.workers)
    except ValueError as e:
        print(f"lvmd design: {e}", file=sys.stderr)
        return 2
    print(f"lvmd design: {len(results)} configuration(s); {args.out}/results.csv, results.json", file=sys.stderr)
    best = select(results, reqs) if reqs else None
    if not args.no_plots:
        try:
            from lvmd.design.plots import plot

            paths = plot(results, args.out, best)
            print(f"lvmd design: plots {', '.join(Path(p).name for p in paths)}", file=sys.stderr)
        except ImportError:
            print("lvmd design: no plots: matplotlib is not installed (pip install 'lvmd[design]')", file=sys.stderr)
        except ValueError as e:
            print(f"lvmd design: no plots: {e}", file=sys.stderr)
    if reqs:
        sel = {"require": args.require, "selected": best.to_dict() if best else None}
        Path(args.out, "selection.json").write_text(json.dumps(sel, indent=1))
        if best is None:
            print(f"no configuration meets {args.require}", flush=True)
            return 1
        print(
            f"cheapest configuration meeting {args.require}: no. {best.config}: s = {best.s:g} m "
            f"(δ = {best.delta:.2f} /m²), pA = {100 * best.pA:.1f} %, {best.cost:.1f} €/m², "
            f"sigma_d = {best.sigma_d:.2f} mm, Cvg = {best.Cvg:.1f} %",
            flush=True,
        )
    if args.site_out:
        from lvmd.design.seed001 import layout_site

        chosen = best if reqs else (results[0] if len(results) == 1 else None)
        if chosen is None:
            print(
                "lvmd design: --site-out needs one configuration: give --require, or --only with one number",
                file=sys.stderr,
            )
            return 2
        doc = layout_site(study, chosen, seed=study.seed)
        Path(args.site_out).write_text(
            dump_site_toml(
                doc,
                f"lvmd design: configuration {chosen.config} "
                f"(s = {chosen.s:g} m, pA = {100 * chosen.pA:.1f} %); "
                f"try it: lvmd sim --scenario design --site-in {args.site_out}",
            )
        )
        print(
            f"lvmd design: layout of configuration {chosen.config} ({len(doc['sensor'])} cameras) in {args.site_out}",
            file=sys.stderr,
        )
    return 0


def _router_acl(args, site: str) -> dict | None:
    """--roles/--acl FILE: lvmd roles (TOML) made into zenoh access control, or zenoh's own
    `access_control` block (JSON5, read by zenoh's parser) used as it is."""
    import zenoh

    from lvmd.security import acl_config, load_roles

    path = args.acl or args.roles
    if path is None:
        return None
    if path.endswith(".toml"):
        try:
            return acl_config(load_roles(path), site)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: not valid TOML: {e}") from None
    text = Path(path).read_text(encoding="utf-8")
    try:
        cfg = zenoh.Config.from_json5('{"access_control": ' + text + "}")
    except Exception as e:  # zenoh's parser error is the message
        raise ValueError(f"{path}: not a zenoh access_control block: {e}") from None
    return json.loads(cfg.get_json("access_control"))


def cmd_router(args) -> int:
    import zenoh

    from lvmd.bus import config_document
    from lvmd.site import ZenohSettings

    settings = ZenohSettings(mode="router", listen=list(args.listen), connect=list(args.connect or []))
    if args.tls:
        d = Path(args.tls).resolve()  # absolute: the printed config must work from anywhere
        settings.tls = {
            "root_ca": str(d / "ca.pem"),
            "certificate": str(d / f"{args.name}.pem"),
            "private_key": str(d / f"{args.name}.key"),
            "mtls": args.mtls,
        }
        missing = [v for v in settings.tls.values() if isinstance(v, str) and not Path(v).exists()]
        if missing:
            print(
                f"lvmd router: missing {', '.join(missing)} (make them with `lvmd certs --out {args.tls} "
                f"--names {args.name},...`)",
                file=sys.stderr,
            )
            return 2
    if args.acl and args.roles:
        print("lvmd router: give --acl or --roles, not both", file=sys.stderr)
        return 2
    try:
        acl = _router_acl(args, args.site or "*")
    except (OSError, ValueError) as e:
        print(f"lvmd router: {e}", file=sys.stderr)
        return 2
    if acl is not None and not args.users:
        print("lvmd router: access control needs --users (its rules match authenticated user names)", file=sys.stderr)
        return 2
    users = str(Path(args.users).resolve()) if args.users else None
    if users and not Path(users).is_file():
        print(f"lvmd router: --users {args.users}: no such file", file=sys.stderr)
        return 2
    doc = config_document(settings, users_file=users, acl=acl)
    if args.print_config:
        print(doc.text())  # for `zenohd -c FILE`: the same settings, zenoh's own router
        return 0
    from lvmd import service

    stop = threading.Event()
    _stop_on_signals(stop)
    _journal_fields(site=args.site or "", role="router")
    try:
        session = zenoh.open(doc.zenoh())
    except Exception as e:  # zenoh raises ZError for endpoints, ports, TLS files
        raise BusError(f"cannot start the router on {', '.join(args.listen)}: {str(e).split(' at /')[0]}") from None
    service.notify("READY=1", f"STATUS=listening on {', '.join(args.listen)}")
    print(
        f"lvmd router: listening on {', '.join(args.listen)}"
        + (", TLS" if args.tls else "")
        + (", user/password" if args.users else "")
        + (", access control" if acl else "")
        + "; Ctrl-C stops",
        file=sys.stderr,
        flush=True,
    )
    try:
        stop.wait(args.duration)
    finally:
        service.notify("STOPPING=1")
        session.close()
    return 0


def cmd_certs(args) -> int:
    from lvmd.security import make_certs

    if not [n for n in args.names.split(",") if n.strip()]:
        raise UsageError("--names: expected at least one certificate name, e.g. router,acq-1")
    out_dir(args.out, "--out")
    try:
        made = make_certs(
            args.out, [n for n in args.names.split(",") if n], extra_san=[x for x in (args.san or "").split(",") if x]
        )
    except (OSError, ValueError, subprocess.CalledProcessError) as e:
        print(f"lvmd certs: {e}", file=sys.stderr)
        return 2
    print(f"lvmd certs: CA {args.out}/ca.pem; " + ", ".join(f"{n}.pem/{n}.key" for n in made), file=sys.stderr)
    return 0


def cmd_drivers(args) -> int:
    import drivers
    import sims

    for group, table in (("drivers", drivers.registry()), ("simulators", drivers.registry("lvmd.sims", sims.BUILTIN))):
        print(f"{group}:")
        for name, spec in sorted(table.items()):
            print(f"  {name:<14} {spec}")
            if group == "drivers" and args.options:
                for o in drivers.driver_class(name).declared_options:
                    print(f"      {o.describe()}")
    print("scenarios:")
    for name, text in sims.SCENARIOS.items():
        print(f"  {name:<14} {text}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lvmd", description="Distributed Large-Volume Metrology daemon and tools.")
    p.add_argument("--version", action="version", version=f"lvmd {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=1, help="more log output (-vv for debug)")
    p.add_argument(
        "--log",
        choices=["auto", "stderr", "journal"],
        default="auto",
        help="where logs go: journald (structured fields LVMD_SITE, LVMD_DEVICE, ...) or stderr; "
        "auto (default): journald when systemd runs lvmd, else stderr",
    )
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB")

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
    r.set_defaults(func=cmd_run)

    s = sub.add_parser(
        "sim",
        help="serve simulated devices and write their site file",
        description="Simulate a site's devices over real OS transports (ptys) and publish ground truth on "
        "lvm/@v1/<site>/truth/*. Writes the site file that points `lvmd run` at them.",
    )
    s.add_argument("--scenario", default="mscms1", help="scenario name (see `lvmd drivers`); default mscms1")
    s.add_argument("--site-in", help="with --scenario design: the site file of `lvmd design --site-out`")
    s.add_argument("--site-out", required=True, help="where to write the site file")
    s.add_argument("--dir", help="directory for the device links (default: a new temporary directory)")
    s.add_argument(
        "--zenoh", default=DEFAULT_ENDPOINT, help=f"the daemon's zenoh endpoint (default {DEFAULT_ENDPOINT})"
    )
    s.add_argument("--seed", type=int, default=7, help="random seed of the world (default 7)")
    s.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a [zenoh] table for publishing ground truth (a secured site's `sim` user); "
        "the site file written still names --zenoh",
    )
    s.add_argument("--clean", action="store_true", help="no late-cycle errors and no reflection outliers")
    s.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    s.add_argument(
        "--unplug",
        action="append",
        default=[],
        metavar="DEV:AT:FOR",
        help="pull device DEV at AT s for FOR s (repeatable), e.g. cricket-A:5:2",
    )
    s.set_defaults(func=cmd_sim)

    d = sub.add_parser(
        "demo",
        help="simulated site + daemon in one command, printing the probe tip",
        description="Start `lvmd sim` and the daemon together and print the fused probe tip V.",
    )
    d.add_argument("--scenario", default="mscms1", help="scenario (default mscms1)")
    d.add_argument("--zenoh", default=DEFAULT_ENDPOINT, help=f"daemon endpoint (default {DEFAULT_ENDPOINT})")
    d.add_argument("--seed", type=int, default=7)
    d.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    d.set_defaults(func=cmd_demo)

    w = sub.add_parser(
        "watch",
        help="print points (or obs, diag, status, truth) from the bus",
        description="Subscribe to a running site and print what arrives.",
    )
    w.add_argument("--site", help="site name (default: every site)")
    w.add_argument("--connect", help=f"zenoh endpoint to join (default {DEFAULT_ENDPOINT})")
    w.add_argument("--what", choices=["points", "obs", "diag", "status", "truth"], default="points")
    w.add_argument("--json", action="store_true", help="print the raw JSON samples")
    w.add_argument("--last", action="store_true", help="with points: first print each target's newest point")
    w.add_argument("--zenoh-config", metavar="FILE", help="a [zenoh] table (TLS, user, password_file) to join with")
    w.add_argument(
        "--duration",
        type=non_negative_float,
        help="stop after this many seconds (0: with --last, print the newest points and exit)",
    )
    w.set_defaults(func=cmd_watch)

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
    v.set_defaults(func=cmd_devices)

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
    f.set_defaults(func=cmd_fuse)

    rc = sub.add_parser(
        "record",
        help="run a site and record every device's bytes and observations",
        description="Run the daemon like `lvmd run` and write, per device, every byte (CAN frame, "
        "HID report) in both directions with host time stamps (lvm.rec/1, "
        "docs/recording.md), plus observations.jsonl and the site file, into DIR.",
    )
    rc.add_argument("--site", required=True, help="site file")
    rc.add_argument("--out", required=True, help="recording directory (created)")
    rc.add_argument("--duration", type=positive_float, help="stop after this many seconds (default: until Ctrl-C)")
    rc.add_argument("--gzip", action="store_true", help="compress the device recordings (.rec.jsonl.gz)")
    rc.set_defaults(func=cmd_record)

    rp = sub.add_parser(
        "replay",
        help="feed a recording through the drivers and fusion again",
        description="Replay DIR (from `lvmd record`) through the same drivers, device clocks and "
        "fusion; publish observations and points as live and write lvm.point/1 "
        "lines. --pace fast (default) is deterministic: the same recording always "
        "gives the same points.",
    )
    rp.add_argument("dir", metavar="DIR", help="recording directory")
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
    rp.set_defaults(func=cmd_replay)

    sg = sub.add_parser(
        "sigma",
        help="estimate each sensor's σ̂ from observations of reference positions",
        description="Calibration-phase σ̂ (book §§6.4.1/6.5.1/6.6.1): lvm.obs/1 JSONL on stdin, "
        "reference positions (lvm.point/1 lines: a tracker's points, an artefact, or "
        "`lvmd watch --what truth --json` of a simulator) in --reference. Prints the "
        "lvm.sigma/1 artefact (per sensor and component: M, mean, zero-mean RMS σ̂, "
        "SD, χ² normality test) and a table on stderr.",
    )
    sg.add_argument("--site", required=True, help="site file")
    sg.add_argument("--reference", required=True, help="JSONL of reference positions (target, t_ns, x)")
    sg.add_argument(
        "--max-dt",
        type=positive_float,
        default=0.002,
        help="largest time between an observation and its reference, s (default 0.002)",
    )
    sg.add_argument("--out", help="write the artefact here instead of stdout")
    sg.set_defaults(func=cmd_sigma)

    de = sub.add_parser(
        "design",
        help="network design: seed 001's Monte Carlo of density × mix × cost",
        description="Simulate triangulation networks at every (density, mix) configuration "
        "(seed 001 §3.1) with the fusion's batched GLS and write DIR/results.csv "
        "and DIR/results.json (mm, €/m², %). Resumable: finished configurations "
        "are kept in DIR/configs/.",
    )
    de.add_argument("--spec", help="study file (TOML: [study], two [[type]] tables)")
    de.add_argument("--preset", help="a built-in study: seed001 (the paper's application, Table 1)")
    de.add_argument("--out", required=True, help="output directory (created; reused to resume)")
    de.add_argument("--only", help="configuration numbers, e.g. 1,13,33")
    de.add_argument("--reps", type=positive_int, help="repositionings R per configuration")
    de.add_argument("--points", type=positive_int, help="points M per repositioning")
    de.add_argument("--min-devices", type=int, choices=[2, 3], help="coverage rule: N ≥ 2 (paper) or N ≥ 3")
    de.add_argument("--seed", type=int)
    de.add_argument(
        "--weighting",
        choices=["angles", "pose"],
        help="GLS weights: angles (the paper's eq. 18) or pose (also the devices' calibration σ)",
    )
    de.add_argument("--workers", type=positive_int, help="processes (default: one per core)")
    de.add_argument(
        "--analytic",
        action="store_true",
        help="predict σ_d by the law of propagation of uncertainty instead of sampling the noise "
        "(layouts and points are still drawn; fewer --reps suffice)",
    )
    de.add_argument("--no-plots", action="store_true", help="do not draw the σ_d and cost maps")
    de.add_argument(
        "--site-out",
        help="write the selected configuration's layout as a site file "
        "(`lvmd sim --scenario design --site-in FILE` simulates it)",
    )
    de.add_argument("--require", help='select the cheapest configuration meeting these, e.g. "sigma_d<=5,Cvg>=95"')
    de.set_defaults(func=cmd_design)

    ro = sub.add_parser(
        "router",
        help="run a zenoh router for a multi-host site (TLS, users, access control)",
        description="A zenoh session in router mode (zenohd with the same settings works in its "
        "place). --tls DIR uses DIR/ca.pem and DIR/<name>.pem/.key from `lvmd certs`; "
        "--users is zenoh's user:password dictionary; --roles a TOML of user lists "
        "per role (acquire, fuse, observe, sim) turned into a default-deny access "
        "control (docs/operations.md).",
    )
    ro.add_argument("--listen", action="append", required=True, help="endpoint, e.g. tls/0.0.0.0:7447 (repeatable)")
    ro.add_argument("--connect", action="append", help="other routers to join (repeatable)")
    ro.add_argument("--tls", metavar="DIR", help="certificate directory")
    ro.add_argument("--name", default="router", help="certificate name in --tls DIR (default router)")
    ro.add_argument("--mtls", action="store_true", help="require client certificates too")
    ro.add_argument("--users", metavar="FILE", help="user:password lines (zenoh usrpwd dictionary)")
    ro.add_argument("--roles", metavar="FILE", help="roles TOML → access control (needs --users)")
    ro.add_argument(
        "--acl",
        metavar="FILE",
        help="access control: a roles TOML (as --roles) or zenoh's own access_control block (JSON5)",
    )
    ro.add_argument(
        "--print-config",
        action="store_true",
        help="print the zenoh configuration (JSON) and exit: `zenohd -c FILE` runs the same router",
    )
    ro.add_argument("--site", help="restrict the access control to this site's keys (default: every site)")
    ro.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    ro.set_defaults(func=cmd_router)

    ce = sub.add_parser("certs", help="make a test CA and certificates for TLS links (openssl)")
    ce.add_argument("--out", required=True, help="directory")
    ce.add_argument("--names", required=True, help="comma-separated names, e.g. router,acq-1,fus-1")
    ce.add_argument(
        "--san",
        help="more subject alternative names for every certificate, e.g. "
        "DNS:router.hall,IP:10.0.0.5 (a node verifies the name or address it connects to)",
    )
    ce.set_defaults(func=cmd_certs)

    g = sub.add_parser("drivers", help="list registered drivers, simulators and scenarios")
    g.add_argument("--options", action="store_true", help="also each driver's [[device]] options (name, type, default)")
    g.set_defaults(func=cmd_drivers)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose, args.log)
    try:
        return args.func(args)
    except LvmdError as e:
        print(f"lvmd {args.verb}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        return 0
    except OSError as e:  # a file or directory that cannot be made, read or written
        where = f"{e.filename}: " if e.filename else ""
        print(f"lvmd {args.verb}: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except Exception as e:  # a bug still ends in one line; -vv shows where
        log.debug("internal error", exc_info=True)
        print(
            f"lvmd {args.verb}: internal error, please report it: {type(e).__name__}: {e} "
            "(run with -vv for the traceback)",
            file=sys.stderr,
        )
        return 70


if __name__ == "__main__":
    sys.exit(main())
