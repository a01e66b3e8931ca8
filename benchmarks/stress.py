"""Partition scaling of the fusion (issue 13 item 3): K laser trackers at 1 kHz each, every one
measuring its own moving reflector, fused in dynamic mode (a point per update) by 1, 2 and 4
`lvmd run --role fuse --targets …` processes.

The trackers are synthetic (the issue allows it): one publisher process (`--publish`, this script)
makes each tracker's hybrid observations (d, θ, φ with the site's σ, book §2.4.2) at 1 kHz. It
encodes every burst of the run before it starts (a burst: each tracker's readings of the last
`--burst-ms`, one lvm.obsbatch/1 batch per tracker), says "ready", then sends each burst when it
falls due, with the start time added to the readings' `t_ns`: one lvm.obsnode/1 sample per burst
(`--obs-wire node`, as an acquisition node with `obs_wire = "node"`) or one sample per tracker
(`--obs-wire batch`). So the load generator costs a put per burst during the run, not an
`Observation` per reading, and leaves the cores to the fusion nodes (the publisher made its
observations live before 2026-12-18 and took 26–48 % of a core at 8,000–24,000 observations/s).
Its seq runs per stream, so the fusion nodes' gap counters see any loss.

This script measures, per partition count P, after `--warmup` seconds:
- points/s: every point of every target, from the fusion nodes' status counters (`points:*`);
- end-to-end latency (receipt − the point's `t_ns`, the reading's time) of the points of
  `--latency-targets` targets, which this script subscribes to (all of them would make this
  subscriber a load of its own);
- the CPU of each process (this one as "subscriber"), the fusion nodes' queues and counters.

When the offered load (K kHz) exceeds what one fusion process can do, its queue grows and the
points/s it achieves is its capacity; the ratio of P = 2 to P = 1 is the scaling the issue asks
for (goal ≥ 1.6×). Each fusion node skips, after reading the header, the batches of targets that
are not its own (lvmd.fusion_loop `_other_partition`), so P nodes do not each decode everything.

    .venv/bin/python benchmarks/stress.py [--trackers 8] [--partitions 1,2,4] [--seconds 15]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.pipeline import cpu_s  # noqa: E402
from lvmd.procs import free_port, stop_group  # noqa: E402
from lvmd.tables import dump_site_toml  # noqa: E402

RATE_HZ = 1000.0
RADIUS_M = 8.0
#: σ of the synthetic trackers (book §2.4.2, 2σ: angles 18 µm + 3 µm/m, ADM 20 µm + 1.1 µm/m; σ = half)
SIGMA = {"d": 1.0e-5, "d_rel": 5.5e-7, "theta": 1.8e-6, "phi": 1.8e-6}


def tracker_ids(k: int) -> list[tuple[str, str, str]]:
    """(device, sensor, target) of each tracker."""
    return [(f"lt-dev-{i + 1:02d}", f"lt-{i + 1:02d}", f"T{i + 1:02d}") for i in range(k)]


def site_document(k: int, endpoint: str) -> dict:
    """K trackers on a circle of RADIUS_M around the origin, each looking at the centre; every
    target in dynamic mode with a point per update. The devices' transports are never opened
    (the fusion nodes have no devices; the publisher is the acquisition node)."""
    sensors, devices = [], []
    for i, (dev, sensor, target) in enumerate(tracker_ids(k)):
        a = 2 * math.pi * i / k
        sensors.append({"id": sensor, "system": sensor, "kind": "hybrid",
                        "position": [RADIUS_M * math.cos(a), RADIUS_M * math.sin(a), 1.6],
                        "rotation": [0.0, 0.0, math.remainder(a + math.pi, 2 * math.pi)], "sigma": dict(SIGMA),
                        "driver": "emscon"})
        devices.append({"id": dev, "driver": "emscon", "transport": "socket://127.0.0.1:9", "sensor": sensor,
                        "target": target, "rate_hz": RATE_HZ})
    return {"site": {"name": "stress", "epoch_window_s": 0.0005},
            "zenoh": {"mode": "peer", "listen": [], "connect": [endpoint], "scouting_multicast": False},
            "diagnostics": {"alpha": 0.01, "dof_mode": "redundancy"},
            "sensor": sensors, "device": devices,
            "fusion": {"mode": "dynamic", "dynamic_rate_hz": 0.0}}


def target_positions(t: np.ndarray, k: int) -> np.ndarray:
    """(k, n, 3): target i on a 0.3 m circle at 0.05 Hz around its own point near the centre."""
    i = np.arange(k)[:, None]
    c = np.stack([0.5 * np.cos(2 * np.pi * i / k), 0.5 * np.sin(2 * np.pi * i / k)], -1)
    w = 2 * np.pi * 0.05 * t[None, :] + i
    return np.stack([c[..., 0] + 0.3 * np.cos(w), c[..., 1] + 0.3 * np.sin(w), 1.0 + 0.1 * np.sin(w)], -1)


Burst = tuple[int, list[tuple[str, bytes, int, int]]]


def prepare(site, seconds: float, burst_ms: float, seed: int = 1) -> list[Burst]:
    """Every burst of the run, encoded before it starts: (its time after the start in ns, each
    tracker's lvm.obsbatch/1 batch as (device, bytes, offset of its rows, rows)). The readings' `t_ns` are
    relative to the start (noise drawn with the site's σ); `send` adds the start time, so the
    publisher's work during the run is a put per burst, not an `Observation` per reading."""
    from lvmd import obsbatch
    from lvmd.model import Observation

    ids = tracker_ids(len(site.devices))
    k = len(ids)
    pos = np.array([site.sensors[s].position for _, s, _ in ids])
    Rt = np.array([site.sensors[s].R.T for _, s, _ in ids])
    rng = np.random.default_rng(seed)
    period_ns = int(1e9 / RATE_HZ)
    per_burst = max(1, round(burst_ms * 1e6 / period_ns))
    n = int(seconds * RATE_HZ) // per_burst * per_burst
    t_ns = period_ns * np.arange(n)
    X = target_positions(t_ns / 1e9, k)  # (k, n, 3)
    loc = np.einsum("kij,knj->kni", Rt, X - pos[:, None, :])
    d = np.linalg.norm(loc, axis=-1)
    s_d = SIGMA["d"] + SIGMA["d_rel"] * d
    meas = np.stack([d + rng.normal(0.0, s_d),
                     np.arctan2(loc[..., 1], loc[..., 0]) + rng.normal(0.0, SIGMA["theta"], d.shape),
                     np.arcsin(loc[..., 2] / d) + rng.normal(0.0, SIGMA["phi"], d.shape)], -1).tolist()
    var = (s_d**2).tolist()
    bursts = []
    for b in range(0, n, per_burst):
        batches = []
        for j, (dev, sensor, target) in enumerate(ids):
            obs = [Observation(site.name, sensor, target, int(t_ns[m]), m, "hybrid",
                               dict(zip(("d", "theta", "phi"), meas[j][m], strict=True)),
                               np.diag([var[j][m], SIGMA["theta"] ** 2, SIGMA["phi"] ** 2]), t_host_ns=0)
                   for m in range(b, b + per_burst)]
            payload = obsbatch.encode(obs, dev)
            _, _, h, rows = obsbatch.PREAMBLE.unpack_from(payload)
            batches.append((dev, payload, obsbatch.PREAMBLE.size + h, rows))
        # a burst goes when its last reading is due, as a node reading its devices every burst_ms
        bursts.append((int(t_ns[b + per_burst - 1]), batches))
    return bursts


def send(bus, bursts: list[Burst], obs_wire: str) -> int:
    """Put each burst when it is due: every tracker's batch (`obs_wire` "batch", one sample per
    device read as an acquisition node's default) or all of them in one lvm.obsnode/1 sample
    ("node"). Each row's `t_ns` gets the start time added and `t_host_ns` the time of the put."""
    from lvmd import obsbatch, obsnode

    dtype = obsbatch.row_dtype(())
    node_key, sent = bus.keys.obsnode("stress"), 0
    t0_ns = time.time_ns()
    for due_ns, batches in bursts:
        wait = (t0_ns + due_ns - time.time_ns()) / 1e9
        if wait > 0:
            time.sleep(wait)
        now = time.time_ns()
        parts = []
        for _, payload, offset, n in batches:
            buf = bytearray(payload)
            rows = np.frombuffer(buf, dtype=dtype, count=n, offset=offset)
            rows["t_ns"] += t0_ns
            rows["t_host_ns"] = now
            parts.append(bytes(buf))
            sent += n
        if obs_wire == "node":
            for sample in obsnode.join(parts):
                bus.put(node_key, sample, None)
        else:
            for (device, *_), part in zip(batches, parts, strict=True):
                bus.put(bus.keys.obsbatch(device), part, None)
    return sent


def publish(site_file: str, seconds: float, burst_ms: float, obs_wire: str, seed: int = 1) -> None:
    """The synthetic acquisition node (`--publish`): prepare every burst, say "ready" on stdout,
    then send them as they fall due."""
    from lvmd.bus import Bus
    from lvmd.siteload import load_site

    site = load_site(site_file)
    t = time.monotonic()
    bursts = prepare(site, seconds, burst_ms, seed)
    print(json.dumps({"ready": len(bursts), "prepare_s": round(time.monotonic() - t, 1)}), flush=True)
    bus = Bus(site.name, site.zenoh)
    sent = send(bus, bursts, obs_wire)
    print(json.dumps({"published": sent}), flush=True)
    bus.close()


def split(targets: list[str], p: int) -> list[list[str]]:
    return [targets[i::p] for i in range(p)]


def points_rate(made: dict[str, list[tuple[int, int]]], t0_ns: int, t1_ns: int) -> float:
    """Points made per second by all partitions over [t0, t1]: per partition, the difference of its
    points counters between its last status sample at or before t0 and its first at or after t1
    (a status sample a second), over their times."""
    rate = 0.0
    for samples in made.values():
        before = [s for s in samples if s[0] <= t0_ns] or samples[:1]
        after = [s for s in samples if s[0] >= t1_ns] or samples[-1:]
        (ta, na), (tb, nb) = before[-1], after[0]
        if tb > ta:
            rate += (nb - na) / ((tb - ta) / 1e9)
    return rate


def wait_ready(log: Path, proc: subprocess.Popen, timeout_s: float = 300.0) -> dict:
    """The publisher's "ready" line (it has prepared every burst and now sends)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for line in log.read_text().splitlines():
            if line.startswith('{"ready"'):
                return json.loads(line)
        if proc.poll() is not None:
            raise SystemExit(f"the publisher stopped before it was ready: {log.read_text()[-2000:]}")
        time.sleep(0.2)
    raise SystemExit(f"the publisher was not ready after {timeout_s:.0f} s ({log})")


def measure(k: int, partitions: int, seconds: float, warmup: float, burst_ms: float, work: Path,
            point_wire: str = "batch", obs_wire: str = "node", latency_targets: int = 2) -> dict:
    """One run: the publisher, `partitions` fusion nodes and this process's subscriber."""
    from lvmd.bus import Bus, client_settings
    from lvmd.pointbatch import point_dicts

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    doc = site_document(k, ep)
    doc["zenoh"] = {"mode": "peer", "listen": [ep], "connect": [], "scouting_multicast": False}
    site_pub = work / "site-publisher.toml"
    site_pub.write_text(dump_site_toml(doc, "benchmarks/stress.py: the synthetic acquisition node"))
    doc["zenoh"] = {"mode": "peer", "listen": [], "connect": [ep], "scouting_multicast": False}
    site_fuse = work / "site.toml"
    site_fuse.write_text(dump_site_toml(doc, f"benchmarks/stress.py: {k} trackers at 1 kHz"))
    procs: dict[str, subprocess.Popen] = {}
    targets = [t for *_, t in tracker_ids(k)]
    total = warmup + seconds + 6.0  # the fusion nodes start after the publisher is ready
    try:
        log = work / "publisher.log"
        procs["publisher"] = subprocess.Popen(
            [sys.executable, __file__, "--publish", str(site_pub), "--seconds", str(total),
             "--burst-ms", str(burst_ms), "--obs-wire", obs_wire],
            stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)
        ready = wait_ready(log, procs["publisher"])
        print(f"  publisher ready: {ready['ready']} bursts prepared in {ready['prepare_s']} s", flush=True)
        for i, part in enumerate(split(targets, partitions)):
            extra = ["--targets", ",".join(part)] if partitions > 1 else []
            procs[f"fuse-{i + 1}"] = subprocess.Popen(
                [sys.executable, "-m", "lvmd.cli", "run", "--site", str(site_fuse), "--role", "fuse", *extra,
                 "--point-wire", point_wire],
                stdout=open(work / f"fuse-{i + 1}.log", "w"), stderr=subprocess.STDOUT, start_new_session=True,
                cwd=ROOT)
        bus = Bus("stress", client_settings(ep))
        lock = threading.Lock()
        lat: list[int] = []
        counting = [False]
        status: dict[str, dict] = {}
        made: dict[str, list[tuple[int, int]]] = {}  # partition → (status t_ns, points made so far)

        def on_points(key: str, payload: bytes) -> None:
            t = time.time_ns()
            if counting[0]:
                points = point_dicts(payload)
                with lock:
                    lat.extend(t - p["t_ns"] for p in points)

        def on_status(key: str, payload: bytes) -> None:
            d = json.loads(payload)
            if d.get("device") == "fusion":
                part = json.dumps(d.get("partition"))
                status[part] = d
                points = sum(v for c, v in (d.get("counters") or {}).items() if c.startswith("points:"))
                made.setdefault(part, []).append((d["t_ns"], points))

        # latency from a few targets' points (every target's would make this subscriber the load)
        subs = [bus.subscribe(bus.keys.pointbatch(t), on_points) for t in targets[:latency_targets]]
        bus.subscribe(bus.keys.status("fusion"), on_status)
        time.sleep(warmup)
        c0 = {n: cpu_s(p.pid) for n, p in procs.items()}
        c0["subscriber"] = cpu_s(os.getpid())
        counting[0] = True
        t0, t0_ns = time.monotonic(), time.time_ns()
        time.sleep(seconds)
        counting[0] = False
        dt, t1_ns = time.monotonic() - t0, time.time_ns()
        c1 = {n: cpu_s(p.pid) for n, p in procs.items() if p.poll() is None}
        c1["subscriber"] = cpu_s(os.getpid())
        time.sleep(1.5)  # a status sample of each node after the window
        for sub in subs:
            sub.undeclare()
        bus.close()
        with lock:
            ms = np.array(lat, float) / 1e6
        fused = list(status.values())
        return {
            "partitions": partitions,
            "offered_obs_per_s": k * RATE_HZ,
            "points_per_s": points_rate(made, t0_ns, t1_ns),
            "latency_targets": targets[:latency_targets],
            "latency_points": len(ms),
            "latency_p50_ms": float(np.percentile(ms, 50)) if len(ms) else float("nan"),
            "latency_p99_ms": float(np.percentile(ms, 99)) if len(ms) else float("nan"),
            "cpu_percent": {n: 100.0 * (c1[n] - c0[n]) / dt for n in c1},
            "queues": [s.get("queue") for s in fused],
            "lost": {c: sum((s.get("counters") or {}).get(c, 0) for s in fused)
                     for c in ("seq_gaps", "missing", "queue_full", "late_observations")},
            "sequence": [s.get("sequence") for s in fused],
            "tracker": [s.get("tracker") for s in fused],
            "busy_s": [s.get("busy_s") for s in fused],
        }
    finally:
        for p in procs.values():
            stop_group(p)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trackers", type=int, default=8, help="laser trackers at 1 kHz (default 8: 8,000 obs/s)")
    ap.add_argument("--partitions", default="1,2,4", help="fusion process counts to measure (default 1,2,4)")
    ap.add_argument("--seconds", type=float, default=15.0, help="measurement window per count (default 15 s)")
    ap.add_argument("--warmup", type=float, default=8.0, help="seconds before measuring (default 8)")
    ap.add_argument("--burst-ms", type=float, default=5.0,
                    help="how often the synthetic node reads its devices (default 5 ms: 5 readings per batch)")
    ap.add_argument("--point-wire", choices=["batch", "json"], default="batch",
                    help="how the fusion nodes publish points (default batch: lvm.pointbatch/1)")
    ap.add_argument("--obs-wire", choices=["node", "batch"], default="node",
                    help="how the synthetic node sends a burst (default node: one lvm.obsnode/1 sample of every "
                         "tracker's batch, as `obs_wire = \"node\"`; batch: a sample per tracker)")
    ap.add_argument("--latency-targets", type=int, default=2,
                    help="targets whose points this script receives for the latency (default 2); points/s "
                         "is every target's, from the fusion nodes' status counters")
    ap.add_argument("--json", action="store_true", help="print the results as JSON too")
    ap.add_argument("--publish", metavar="SITE", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.publish:
        publish(args.publish, args.seconds, args.burst_ms, args.obs_wire)
        return
    work = Path(tempfile.mkdtemp(prefix="lvmd-stress-"))
    results = []
    for p in [int(x) for x in args.partitions.split(",")]:
        r = measure(args.trackers, p, args.seconds, args.warmup, args.burst_ms, work, args.point_wire, args.obs_wire,
                    args.latency_targets)
        results.append(r)
        fuse_cpu = sum(v for n, v in r["cpu_percent"].items() if n.startswith("fuse"))
        print(f"{p} partition(s): offered {r['offered_obs_per_s']:.0f} obs/s, fused {r['points_per_s']:.0f} points/s; "
              f"latency ({len(r['latency_targets'])} targets, {r['latency_points']} points) p50 {r['latency_p50_ms']:.1f} ms p99 {r['latency_p99_ms']:.1f} ms; queues {r['queues']}; "
              f"cpu " + ", ".join(f"{n} {v:.0f} %" for n, v in r["cpu_percent"].items())
              + f" (fusion {fuse_cpu:.0f} %); lost {r['lost']}", flush=True)
    base = results[0]["points_per_s"]
    for r in results[1:]:
        print(f"throughput {r['partitions']} / {results[0]['partitions']} partition(s): "
              f"{r['points_per_s'] / base:.2f}×" + (" (goal ≥ 1.6× from 1 to 2)" if r["partitions"] == 2 else ""))
    print(f"work directory: {work}")
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
