"""Partition scaling of the fusion (issue 13 item 3): K laser trackers at 1 kHz each, every one
measuring its own moving reflector, fused in dynamic mode (a point per update) by 1, 2 and 4
`lvmd run --role fuse --targets …` processes.

The trackers are synthetic (the issue allows it): one publisher process (`--publish`, this script)
makes each tracker's hybrid observations (d, θ, φ with the site's σ, book §2.4.2) at 1 kHz and
publishes them as an acquisition node does, one lvm.obsbatch/1 sample per device read, a read
every `--burst-ms`. Its seq runs per stream, so the fusion nodes' gap counters see any loss. This
script subscribes to the points and measures, per partition count P, after `--warmup` seconds:
points/s (the throughput: every update of every track), end-to-end latency (receipt − the point's
`t_ns`, the reading's time), the CPU of each process, the fusion nodes' queues and counters.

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


def publish(site_file: str, seconds: float, burst_ms: float, seed: int = 1) -> None:
    """The synthetic acquisition node: every burst, each tracker's readings since the last one
    as one batch on obsbatch/<device> (noise drawn with the site's σ)."""
    from lvmd import obsbatch
    from lvmd.bus import Bus
    from lvmd.model import Observation
    from lvmd.siteload import load_site

    site = load_site(site_file)
    bus = Bus(site.name, site.zenoh)
    ids = tracker_ids(len(site.devices))
    k = len(ids)
    pos = np.array([site.sensors[s].position for _, s, _ in ids])
    Rt = np.array([site.sensors[s].R.T for _, s, _ in ids])
    rng = np.random.default_rng(seed)
    seq = [0] * k
    period_ns = int(1e9 / RATE_HZ)
    t0_ns = time.time_ns()
    next_ns = t0_ns
    sent = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        now = time.time_ns()
        n = (now - next_ns) // period_ns + 1
        if n <= 0:
            time.sleep(burst_ms / 1e3)
            continue
        t_ns = next_ns + period_ns * np.arange(n)
        next_ns += n * period_ns
        X = target_positions((t_ns - t0_ns) / 1e9, k)  # (k, n, 3)
        loc = np.einsum("kij,knj->kni", Rt, X - pos[:, None, :])
        d = np.linalg.norm(loc, axis=-1)
        s_d = SIGMA["d"] + SIGMA["d_rel"] * d
        meas = np.stack([d + rng.normal(0.0, s_d),
                         np.arctan2(loc[..., 1], loc[..., 0]) + rng.normal(0.0, SIGMA["theta"], d.shape),
                         np.arcsin(loc[..., 2] / d) + rng.normal(0.0, SIGMA["phi"], d.shape)], -1)
        for j, (dev, sensor, target) in enumerate(ids):
            obs = []
            for m in range(n):
                cov = np.diag([s_d[j, m] ** 2, SIGMA["theta"] ** 2, SIGMA["phi"] ** 2])
                obs.append(Observation(site.name, sensor, target, int(t_ns[m]), seq[j], "hybrid",
                                       {"d": float(meas[j, m, 0]), "theta": float(meas[j, m, 1]),
                                        "phi": float(meas[j, m, 2])}, cov, t_host_ns=now))
                seq[j] += 1
            bus.put(bus.keys.obsbatch(dev), obsbatch.encode(obs, dev), None)
        sent += n * k
        time.sleep(burst_ms / 1e3)
    print(json.dumps({"published": sent}), flush=True)
    bus.close()


def split(targets: list[str], p: int) -> list[list[str]]:
    return [targets[i::p] for i in range(p)]


def measure(k: int, partitions: int, seconds: float, warmup: float, burst_ms: float, work: Path,
            point_wire: str = "batch") -> dict:
    """One run: the publisher, `partitions` fusion nodes and this process's subscriber."""
    from lvmd.bus import Bus, client_settings
    from lvmd.pointbatch import PointFeed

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
    total = warmup + seconds + 3.0
    try:
        procs["publisher"] = subprocess.Popen(
            [sys.executable, __file__, "--publish", str(site_pub), "--seconds", str(total),
             "--burst-ms", str(burst_ms)],
            stdout=open(work / "publisher.log", "w"), stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)
        time.sleep(1.0)
        targets = [t for *_, t in tracker_ids(k)]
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

        def on_points(points: list[dict]) -> None:
            t = time.time_ns()
            if counting[0]:
                with lock:
                    lat.extend(t - p["t_ns"] for p in points)

        def on_status(key: str, payload: bytes) -> None:
            d = json.loads(payload)
            if d.get("device") == "fusion":
                status[json.dumps(d.get("partition"))] = d

        feed = PointFeed(bus, on_points)
        bus.subscribe(bus.keys.status("fusion"), on_status)
        time.sleep(warmup)
        c0 = {n: cpu_s(p.pid) for n, p in procs.items()}
        counting[0] = True
        t0 = time.monotonic()
        time.sleep(seconds)
        counting[0] = False
        dt = time.monotonic() - t0
        c1 = {n: cpu_s(p.pid) for n, p in procs.items() if p.poll() is None}
        time.sleep(1.2)  # a last status sample of each node
        feed.undeclare()
        bus.close()
        with lock:
            ms = np.array(lat, float) / 1e6
        fused = list(status.values())
        return {
            "partitions": partitions,
            "offered_obs_per_s": k * RATE_HZ,
            "points_per_s": len(ms) / dt,
            "latency_p50_ms": float(np.percentile(ms, 50)) if len(ms) else float("nan"),
            "latency_p99_ms": float(np.percentile(ms, 99)) if len(ms) else float("nan"),
            "cpu_percent": {n: 100.0 * (c1[n] - c0[n]) / dt for n in c1},
            "queues": [s.get("queue") for s in fused],
            "lost": {c: sum((s.get("counters") or {}).get(c, 0) for s in fused)
                     for c in ("seq_gaps", "missing", "queue_full", "late_observations")},
            "sequence": [s.get("sequence") for s in fused],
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
    ap.add_argument("--json", action="store_true", help="print the results as JSON too")
    ap.add_argument("--publish", metavar="SITE", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.publish:
        publish(args.publish, args.seconds, args.burst_ms)
        return
    work = Path(tempfile.mkdtemp(prefix="lvmd-stress-"))
    results = []
    for p in [int(x) for x in args.partitions.split(",")]:
        r = measure(args.trackers, p, args.seconds, args.warmup, args.burst_ms, work, args.point_wire)
        results.append(r)
        fuse_cpu = sum(v for n, v in r["cpu_percent"].items() if n.startswith("fuse"))
        print(f"{p} partition(s): offered {r['offered_obs_per_s']:.0f} obs/s, fused {r['points_per_s']:.0f} points/s; "
              f"latency p50 {r['latency_p50_ms']:.1f} ms p99 {r['latency_p99_ms']:.1f} ms; queues {r['queues']}; "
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
