"""The separate subscriber process of benchmarks/pipeline.py: joins the daemon's zenoh, and for
`--duration` seconds records every point's latency (receive time − the point's `t_ns`, the site
time of the measurement), every observation's sequence gaps per stream (sensor, target; summed per
device), and the last status samples. Writes a JSON summary to `--out`, and with `--series` every
observation's and tracked point's times (benchmarks/tail.py reads them).

Observation batches are read from their columns (`--obs-objects`: an `Observation` per row, as
before): this process shares the two cores with lvmd's, and its own per-row objects once added
≈ 24 ms to the p99 it measured (docs/performance.md, "a ninth session")."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from array import array
from collections import Counter, defaultdict

import numpy as np

from lvmd import obsbatch, obsnode
from lvmd.bus import Bus, client_settings
from lvmd.daemon import SWITCH_INTERVAL_S
from lvmd.heap import freeze_startup_objects
from lvmd.model import Observation
from lvmd.obsbatch import NULL_T_HOST, NULL_TARGET
from lvmd.obsfeed import ObservationFeed
from lvmd.plainobs import PlainReader
from lvmd.pointbatch import PointFeed
from lvmd.sequence import stream_name, stream_of


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--site", required=True)
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--warmup", type=float, default=0.0, help="seconds to ignore first")
    ap.add_argument("--out", required=True)
    ap.add_argument("--obs-objects", dest="obs_columns", action="store_false",
                    help="decode every observation into an lvmd Observation (lvmd.obsfeed), as before; "
                         "by default batches are read from their columns, which costs this process less")
    ap.add_argument("--series", help="also write every observation's (receive, host arrival) times in ns and "
                                     "device, and every tracked point's (receive, t_ns) and target, to this .npz")
    args = ap.parse_args()
    bus = Bus(args.site, client_settings(args.connect))
    lock = threading.Lock()
    lat: dict[str, array] = defaultdict(lambda: array("d"))
    # Every figure is kept in a typed array, not a list of floats or tuples: a full garbage
    # collection walks every list element, and over a 10-minute soak this process's collections grew
    # to 668 ms (58 of them, 12.3 s in all), which it then measured as lvmd's latency.
    target_lat: dict[str, array] = defaultdict(lambda: array("d"))   # tracked points, per target
    obs_lat = array("d")
    dev_lat: dict[str, tuple[array, array]] = defaultdict(lambda: (array("d"), array("d")))  # since t_ns, host
    series = (array("q"), array("q"), array("h"))   # receive, host arrival, device index (--series)
    point_series = (array("q"), array("q"), array("h"))   # receive, t_ns, target index of tracked points
    devices: dict[str, int] = {}   # the series' device and target indices
    point_targets: dict[str, int] = {}
    counts: Counter[str] = Counter()
    last_seq: dict[str, int] = {}
    gaps: Counter[str] = Counter()
    restarts: Counter[str] = Counter()
    status: dict[str, dict] = {}
    t_start = time.monotonic() + args.warmup
    measuring = threading.Event()

    def keep(columns: tuple[array, array, array], a: int, b: int, index: int) -> None:
        columns[0].append(a)
        columns[1].append(b)
        columns[2].append(index)

    def one_obs(dev: str, stream: str, seq: int, t_ns: int, host: int, now: int, on: bool) -> None:
        """One observation's sequence gap (always, so the first measured one has a predecessor)
        and, while measuring, its latencies (`host` 0: no host arrival time). Under `lock`."""
        prev = last_seq.get(stream)
        if prev is not None and on:
            if seq > prev + 1:
                gaps[dev] += seq - prev - 1
            elif seq <= prev:
                restarts[dev] += 1
        last_seq[stream] = seq
        if not on:
            return
        counts["obs"] += 1
        if host:
            obs_lat.append((now - host) / 1e6)
            if args.series:
                keep(series, now, host, devices.setdefault(dev, len(devices)))
        since_t, since_host = dev_lat[dev]
        since_t.append((now - t_ns) / 1e6)
        since_host.append((now - (host or t_ns)) / 1e6)

    def on_points(points) -> None:  # lvm.point/1 objects, from lvm.pointbatch/1 or not (lvmd.pointbatch)
        now = time.time_ns()
        if not measuring.is_set():
            return
        with lock:
            counts["point_samples"] += 1
            for p in points:
                ms = (now - p["t_ns"]) / 1e6
                lat[p.get("method", "?")].append(ms)
                if p.get("method") == "tracked":
                    target_lat[p.get("target", "?")].append(ms)
                    if args.series:
                        target = p.get("target", "?")
                        keep(point_series, now, p["t_ns"], point_targets.setdefault(target, len(point_targets)))
                counts[f"points:{p.get('verdict')}"] += 1

    def on_obs(observations) -> None:  # lvm.obsbatch/1 or lvm.obs/1, decoded by lvmd.obsfeed
        now = time.time_ns()
        with lock:
            on = measuring.is_set()
            counts["samples"] += on
            for o in observations:
                one_obs(o.raw.get("device", o.sensor), stream_of(o), o.seq, o.t_ns, o.t_host_ns or 0, now, on)
                if on and counts["obs"] % 50 == 1:  # the lvm.obs/1 size, for the floor of benchmarks/floor.py
                    counts["json_sampled"] += 1
                    counts["json_bytes"] += len(o.to_json())

    def on_batch(batch: obsbatch.Batch, now: int) -> None:
        """One lvm.obsbatch/1 batch read from its columns: no `Observation` per row, so that this
        measuring process's own work (it shares the two cores) adds as little queueing as it can."""
        h = batch.header
        dev, sensors, targets = h["device"], h["sensors"], h["targets"]
        rows = batch.rows()
        cols = zip(rows["t_ns"].tolist(), rows["seq"].tolist(), rows["t_host_ns"].tolist(),
                   rows["sensor"].tolist(), rows["target"].tolist(), rows["nulls"].tolist(), strict=True)
        with lock:
            on = measuring.is_set()
            for t_ns, seq, t_host, s_i, t_i, bits in cols:
                stream = stream_name(sensors[s_i], None if bits & NULL_TARGET else targets[t_i])
                one_obs(dev, stream, seq, t_ns, 0 if bits & NULL_T_HOST else t_host, now, on)
            if on:
                counts["samples_batches"] += 1
                if counts["samples_batches"] % 50 == 1:  # the lvm.obs/1 size, for benchmarks/floor.py
                    sample, _ = obsbatch.decode_batch(batch)
                    if sample:
                        counts["json_sampled"] += 1
                        counts["json_bytes"] += len(sample[0].to_json())

    def on_batch_sample(key: str, payload: bytes) -> None:
        now = time.time_ns()
        parts = obsnode.split(payload) if "/obsnode/" in key else [payload]
        if measuring.is_set():
            with lock:
                counts["samples"] += 1
        for part in parts:
            on_batch(obsbatch.read_batch(part), now)

    def on_status(key: str, payload: bytes) -> None:
        s = json.loads(payload)
        with lock:
            status[key.rsplit("/", 1)[-1]] = s

    obs_subs = ([bus.subscribe(bus.keys.obsbatch("*"), on_batch_sample),
                 bus.subscribe(bus.keys.obsnode("*"), on_batch_sample)] if args.obs_columns else [])
    subs = [PointFeed(bus, on_points), *obs_subs, bus.subscribe(bus.keys.status("*"), on_status)]
    if not args.obs_columns:
        subs.append(ObservationFeed(bus, on_obs))
    else:  # lvm.obs/1 samples of a node that publishes only those (obs_wire "json"), read as lvmd's own
        # readers do (lvmd.plainobs): a subscription on obs/* only while such a node is up, so that
        # this subscriber never makes an "auto" node publish copies
        subs.append(PlainReader(bus, lambda k, p: on_obs([Observation.from_json(p)])))
    freeze_startup_objects()  # this process's own full collections would count as lvmd's latency
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # and so would its callbacks' waits for the GIL (as lvmd.daemon)
    while time.monotonic() < t_start:
        time.sleep(0.05)
    measuring.set()
    t0 = time.monotonic()
    time.sleep(args.duration)
    measuring.clear()
    elapsed = time.monotonic() - t0
    time.sleep(1.2)                        # one more status sample after the window
    for s in subs:
        s.undeclare()
    bus.close()

    def pct(v):
        a = np.asarray(v, float)
        return {"n": int(len(a)), "p50_ms": float(np.percentile(a, 50)) if len(a) else None,
                "p99_ms": float(np.percentile(a, 99)) if len(a) else None,
                "max_ms": float(a.max()) if len(a) else None}
    with lock:
        every = np.concatenate([np.asarray(v, float) for v in lat.values()]) if lat else []
        out = {"elapsed_s": elapsed, "counts": dict(counts), "latency": {m: pct(v) for m, v in lat.items()},
               "latency_all": pct(every),
               "obs_bus_latency": pct(obs_lat),
               "tracked_latency_by_target": {t: pct(v) for t, v in sorted(target_lat.items())},
               "obs_latency_by_device": {d: {"since_t_ns": pct(a), "since_host": pct(b)}
                                         for d, (a, b) in sorted(dev_lat.items())}, "seq_gaps": dict(gaps), "seq_restarts": dict(restarts),
               "status": status}
    with open(args.out, "w") as f:
        json.dump(out, f)
    if args.series:
        np.savez(args.series, recv_ns=np.array(series[0], np.int64), host_ns=np.array(series[1], np.int64),
                 devices=np.array(list(devices)), device=np.array(series[2], np.int16),
                 point_recv_ns=np.array(point_series[0], np.int64), point_t_ns=np.array(point_series[1], np.int64),
                 targets=np.array(list(point_targets)), point_target=np.array(point_series[2], np.int16))


if __name__ == "__main__":
    main()
