"""Full-rate load of the live pipeline (issue 5 item 7): the workshop scenario at the devices' full
rates (emScon 1 kHz, GeoCOM 100 Hz, 12 cameras × 100 Hz, 4 rotary lasers × 50 Hz on two
photodiodes, 16 Cricket beacons, two CAN inclinometers) served by `lvmd sim` in one process, the
daemon `lvmd run` in another, and a separate subscriber process measuring.

Prints: ingest rate; end-to-end latency p50/p99 (the subscriber's receive time − the point's
`t_ns`, the site time of the measurement: the device clock mapped, or the host time the bytes
arrived, so it spans simulator write → driver → bus → fusion → bus → subscriber); lost
observations (gaps in each stream's `seq`, the drivers' own loss counters, the fusion loop's late
and dropped counts); CPU of each process; peak RSS of the daemon. `--soak 600` runs ten minutes
and prints the daemon's RSS at the start and the end.

    .venv/bin/python benchmarks/pipeline.py [--seconds 30] [--mode dynamic|epoch] [--soak 600]

Goal (issue 5): p99 < 10 ms, zero lost observations, RSS growth < 5 % over the soak.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lvmd.procs import free_port, stop_group  # noqa: E402
from lvmd.tables import dump_site_toml  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
#: Driver counters that count observations the device made and lvmd did not get.
LOSS_COUNTERS = ("lost_events", "lost_frames", "seq_gaps", "missed_revolutions", "timeouts", "dropped", "bad_replies",
                 "cut_packets")



def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / TICK


def rss_kb(pid: int, field: str = "VmRSS") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def watched(cmd: list[str], name: str, stalls: Path | None) -> list[str]:
    """`cmd` (a Python command line) under benchmarks/stallwatch.py, logging to `stalls/name.log`."""
    if stalls is None:
        return cmd
    return [cmd[0], str(ROOT / "benchmarks" / "stallwatch.py"), str(stalls / f"{name}.log"), *cmd[1:]]


def lvmd(*args: str, log: Path, stalls: Path | None = None) -> subprocess.Popen:
    return subprocess.Popen(watched([sys.executable, "-m", "lvmd.cli", *args], log.stem, stalls),
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)


def run(seconds: float, warmup: float, mode: str, scenario: str, keep: bool, processes: int = 2,
        rate_hz: float = 0.0, obs_wire: str = "batch", point_wire: str = "batch", series: str | None = None,
        obs_objects: bool = False, stalls: Path | None = None) -> dict:
    work = Path(tempfile.mkdtemp(prefix="lvmd-pipeline-"))
    if stalls is not None:
        stalls.mkdir(parents=True, exist_ok=True)
    ep = f"tcp/127.0.0.1:{free_port()}"
    site_sim = work / "site.toml"
    sim = lvmd("sim", "--scenario", scenario, "--site-out", str(site_sim), "--dir", str(work), "--zenoh", ep,
               log=work / "sim.log", stalls=stalls)
    procs = {"sim": sim}
    try:
        t_end = time.monotonic() + 30
        while not site_sim.exists():
            if sim.poll() is not None or time.monotonic() > t_end:
                raise SystemExit(f"the simulator did not start: {(work / 'sim.log').read_text()[-2000:]}")
            time.sleep(0.1)
        doc = tomllib.loads(site_sim.read_text())
        doc.setdefault("fusion", {})["mode"] = mode
        doc["fusion"]["dynamic_rate_hz"] = rate_hz
        site = work / "site-bench.toml"
        site.write_text(dump_site_toml(doc, f"benchmarks/pipeline.py: {scenario}, fusion mode {mode}, "
                                            f"tracked points ≤ {rate_hz or 'every update'} Hz per target"))
        if processes == 1:
            daemon = procs["daemon"] = lvmd("run", "--site", str(site), "--obs-wire", obs_wire,
                                            "--point-wire", point_wire, log=work / "daemon.log", stalls=stalls)
        else:   # acquisition and fusion in two processes, each with its own interpreter lock
            daemon = procs["daemon"] = lvmd("run", "--site", str(site), "--role", "acquire", "--obs-wire", obs_wire,
                                            log=work / "daemon.log", stalls=stalls)
            procs["fuse"] = lvmd("run", "--site", str(site), "--role", "fuse", "--connect", ep,
                                 "--point-wire", point_wire, log=work / "fuse.log", stalls=stalls)
        out = work / "subscriber.json"
        sub = procs["subscriber"] = subprocess.Popen(watched(
            [sys.executable, str(ROOT / "benchmarks" / "pipeline_subscriber.py"), "--connect", ep,
             "--site", doc["site"]["name"], "--duration", str(seconds), "--warmup", str(warmup), "--out", str(out)]
            + (["--series", series] if series else []) + (["--obs-objects"] if obs_objects else []),
            "subscriber", stalls),
            start_new_session=True, cwd=ROOT)
        time.sleep(warmup)
        c0 = {k: cpu_s(p.pid) for k, p in procs.items()}
        rss0 = {k: rss_kb(p.pid) for k, p in procs.items() if k in ("daemon", "fuse")}
        t0 = time.monotonic()
        rss_samples = []
        while sub.poll() is None:
            time.sleep(1.0)
            if daemon.poll() is not None:
                raise SystemExit(f"the daemon died: {(work / 'daemon.log').read_text()[-3000:]}")
            if time.monotonic() - t0 <= seconds:
                rss_samples.append({k: rss_kb(p.pid) for k, p in procs.items() if k in ("daemon", "fuse")})
                c1 = {k: cpu_s(p.pid) for k, p in procs.items() if p.poll() is None}
                t1 = time.monotonic()
        res = json.loads(out.read_text())
        res["cpu_percent"] = {k: 100.0 * (c1[k] - c0[k]) / (t1 - t0) for k in c1}
        res["rss_kb"] = {k: {"start": rss0[k], "end": (rss_samples[-1] if rss_samples else rss0)[k],
                             "peak": rss_kb(procs[k].pid, "VmHWM")} for k in rss0}
        res["work"] = str(work)
        res["obs_wire"] = obs_wire
        return res
    finally:
        for p in procs.values():
            stop_group(p)
        if not keep:
            import shutil
            shutil.rmtree(work, ignore_errors=True)


def cost_and_floors(res: dict, floor_s: float) -> None:
    """CPU µs per observation of each process, and lvmd's acquisition + fusion against the floor of
    benchmarks/floor.py: a bare zenoh publisher and subscriber moving, at the same rates, one
    lvm.obs/1-sized sample per observation, and one batch-sized sample per batch (issue 13 item 4)."""
    from benchmarks.floor import floor

    n_obs = res["counts"].get("obs", 0)
    if not n_obs:
        print("cost: no observations measured")
        return
    rate = n_obs / res["elapsed_s"]
    per_obs = {k: 1e4 * v * res["elapsed_s"] / n_obs for k, v in res["cpu_percent"].items()}
    print("CPU per observation: " + ", ".join(f"{k} {v:.0f} µs" for k, v in per_obs.items()))
    lvmd_us = per_obs.get("daemon", 0.0) + per_obs.get("fuse", 0.0)
    # the devices' counters only: the fusion node counts the batches it reads as "batches" too
    counters = [s.get("counters") or {} for s in res["status"].values() if s.get("role") != "fuse"]
    batches, batch_bytes = sum(c.get("batches", 0) for c in counters), sum(c.get("batch_bytes", 0) for c in counters)
    json_size = res["counts"].get("json_bytes", 0) / max(res["counts"].get("json_sampled", 0), 1) or 340
    floors = [("one lvm.obs/1 sample per observation", rate, json_size, 1.0)]
    per_sample = n_obs / max(res["counts"].get("samples", 1), 1)
    node = res.get("obs_wire") == "node"
    if batches:
        # with obs_wire node a sample holds several devices' batches: a read's is the devices' own count
        per_read = sum(c.get("observations", 0) for c in counters) / batches if node else per_sample
        floors.append(("one batch sample per read", rate / per_read, batch_bytes / batches, per_read))
        if node:
            size = batch_bytes / batches * per_sample / per_read
            floors.append(("one sample per node flush (lvm.obsnode/1)", rate / per_sample, size, per_sample))
    for what, r, size, per_sample in floors:
        f = floor(r, int(size), floor_s)
        us = (f["pub_us_per_sample"] + f["sub_us_per_sample"]) / per_sample
        print(f"floor, {what}: {r:.0f} samples/s of {size:.0f} B: publisher {f['pub_us_per_sample']:.0f} + "
              f"subscriber {f['sub_us_per_sample']:.0f} µs per sample = {us:.1f} µs per observation "
              f"({f['lost']} lost); lvmd acquire + fuse {lvmd_us:.0f} µs per observation = {lvmd_us / us:.1f}× this floor")


def report(res: dict, soak: bool, verbose: bool = False) -> None:
    st = res["status"]
    fusion = st.get("fusion", {})
    fc = fusion.get("counters", {})
    print(f"window: {res['elapsed_s']:.1f} s")
    print(f"ingest: {res['counts'].get('obs', 0) / res['elapsed_s']:.0f} observations/s on the bus in "
          f"{res['counts'].get('samples', 0) / res['elapsed_s']:.0f} samples/s; "
          f"fusion loop: {fc.get('observations', 0)} observations in total, queue {fusion.get('queue')}")
    if fusion.get("busy_s"):
        print("fusion loop time (s, since start): " + ", ".join(f"{k} {v:.1f}" for k, v in sorted(fusion["busy_s"].items()))
              + f"; tracker {fusion.get('tracker')}")
    pts = {k: v for k, v in res["counts"].items() if k.startswith("points:")}
    print(f"points: {pts} ({sum(pts.values()) / res['elapsed_s']:.0f}/s in "
          f"{res['counts'].get('point_samples', 0) / res['elapsed_s']:.0f} samples/s)")
    for method, l in sorted(res["latency"].items()):
        print(f"latency {method:<11} n={l['n']:<7} p50 {l['p50_ms']:.2f} ms  p99 {l['p99_ms']:.2f} ms  "
              f"max {l['max_ms']:.1f} ms")
    ob = res["obs_bus_latency"]
    if ob["n"]:
        print(f"latency obs (host arrival → subscriber) p50 {ob['p50_ms']:.2f} ms  p99 {ob['p99_ms']:.2f} ms")
    if verbose:
        for dev, l in res.get("obs_latency_by_device", {}).items():
            a, b = l["since_t_ns"], l["since_host"]
            print(f"  {dev:<10} obs: measurement → subscriber p50 {a['p50_ms']:8.2f} p99 {a['p99_ms']:8.2f} ms;"
                  f" host arrival → subscriber p50 {b['p50_ms']:8.2f} p99 {b['p99_ms']:8.2f} ms")
    if verbose:
        for target, l in res.get("tracked_latency_by_target", {}).items():
            print(f"  {target:<10} tracked points n={l['n']:<6} p50 {l['p50_ms']:8.2f} p99 {l['p99_ms']:8.2f} ms")
    losses = {}
    for dev, s in st.items():
        for k, v in (s.get("counters") or {}).items():
            if k in LOSS_COUNTERS and v:
                losses[f"{dev}:{k}"] = v
    gaps = sum(res["seq_gaps"].values())
    fusion_lost = {k: fc.get(k, 0) for k in ("late_observations", "queue_full", "bad_samples") if fc.get(k)}
    print(f"lost: {gaps} by sequence gaps {res['seq_gaps'] or ''}; driver counters {losses or 'none'}; "
          f"fusion {fusion_lost or 'none'}; restarts {res['seq_restarts'] or 'none'}")
    print("cpu: " + ", ".join(f"{k} {v:.0f} %" for k, v in res["cpu_percent"].items()) + f" (of {os.cpu_count()} cores)")
    for name, r in res["rss_kb"].items():
        print(f"{name} RSS: start {r['start'] / 1024:.1f} MiB, end {r['end'] / 1024:.1f} MiB, peak {r['peak'] / 1024:.1f} MiB"
              + (f", growth {100.0 * (r['end'] - r['start']) / r['start']:+.2f} %" if soak else ""))
    la = res["latency_all"]
    print(f"latency all points n={la['n']} p50 {la['p50_ms']:.2f} ms  p99 {la['p99_ms']:.2f} ms")
    worst = la["p99_ms"] if la["n"] else float("nan")
    print(f"goal p99 < 10 ms: {'met' if worst < 10 else 'NOT met'} ({worst:.2f} ms); "
          f"zero lost: {'met' if gaps == 0 and not fusion_lost else 'NOT met'}"
          + (f"; RSS growth < 5 %: {'met' if all(r['end'] < 1.05 * r['start'] for r in res['rss_kb'].values()) else 'NOT met'}"
             if soak else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="measurement window (default 30 s)")
    ap.add_argument("--warmup", type=float, default=15.0, help="seconds before measuring (default 15)")
    ap.add_argument("--mode", choices=["dynamic", "epoch", "static"], default="dynamic",
                    help="fusion mode of every target (default dynamic: a point per observation)")
    ap.add_argument("--scenario", default="workshop-full")
    ap.add_argument("--soak", type=float, metavar="S", help="soak: measure for S seconds (600 for ten minutes)")
    ap.add_argument("--rate-hz", type=float, default=0.0,
                    help="tracked points per target per second ([fusion] dynamic_rate_hz; default 0: every update)")
    ap.add_argument("--processes", type=int, choices=[1, 2], default=2,
                    help="2 (default): `lvmd run --role acquire` and `--role fuse` apart; 1: one `lvmd run`")
    ap.add_argument("--obs-wire", choices=["batch", "auto", "json", "node"], default="batch",
                    help="how the acquisition node publishes (default batch: lvm.obsbatch/1; auto: the same, and "
                         "lvm.obs/1 copies while a subscriber matches obs/<sensor> (lvmd's default; none here); "
                         "json: lvm.obs/1 as before; node: a node's batches of each flush in one lvm.obsnode/1 sample)")
    ap.add_argument("--point-wire", choices=["batch", "json"], default="batch",
                    help="how the fusion node publishes points (default batch: lvm.pointbatch/1; json: lvm.point/1)")
    ap.add_argument("--floor-seconds", type=float, default=10.0,
                    help="seconds of each floor run (benchmarks/floor.py) after the measurement; 0: no floor")
    ap.add_argument("--keep", action="store_true", help="keep the work directory (logs, site files)")
    ap.add_argument("--json", action="store_true", help="print the raw result as JSON too")
    ap.add_argument("--verbose", action="store_true", help="latency per device and per tracked target")
    ap.add_argument("--obs-objects", action="store_true",
                    help="the measuring subscriber decodes every observation into an Observation, as before "
                         "this option existed (default: it reads the batches' columns, which costs it less)")
    ap.add_argument("--stalls", metavar="DIR", type=Path,
                    help="run every process under benchmarks/stallwatch.py, its late wake-ups and garbage "
                         "collections in DIR/<process>.log (benchmarks/tail.py --stalls DIR lines them up)")
    ap.add_argument("--series", metavar="NPZ", help="write every observation's receive and host-arrival times "
                                                    "(ns) and device, and every tracked point's receive time, t_ns "
                                                    "and target, to this file (benchmarks/tail.py reads it)")
    args = ap.parse_args()
    res = run(args.soak or args.seconds, args.warmup, args.mode, args.scenario, args.keep, args.processes, args.rate_hz,
              args.obs_wire, args.point_wire, args.series, args.obs_objects, args.stalls)
    report(res, soak=bool(args.soak), verbose=args.verbose)
    if args.floor_seconds > 0:
        cost_and_floors(res, args.floor_seconds)
    if args.json:
        print(json.dumps({k: v for k, v in res.items() if k != "status"}))


if __name__ == "__main__":
    main()
