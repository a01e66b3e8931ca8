"""Where a benchmarks/pipeline.py run's latency tail is: reads the file of `pipeline.py --series`
(every observation's receive and host-arrival times and device, every tracked point's receive time,
`t_ns` and target) and prints percentiles per device and per target, and the stretches of time in
which the latency went above `--above` ms, so that a tail made by a few stalls can be told from
a machine that is queueing all the time. With `--stalls DIR` (the logs of `pipeline.py --stalls DIR`)
it lists, under each stretch, the late wake-ups and garbage collections of every process from 1 s
before it to 0.3 s after.

    .venv/bin/python benchmarks/pipeline.py --obs-wire node --series /tmp/run.npz [--stalls /tmp/stalls]
    .venv/bin/python benchmarks/tail.py /tmp/run.npz [--above 30] [--episodes 20] [--stalls /tmp/stalls]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def percentiles(ms: np.ndarray) -> str:
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return f"n={len(ms):<7} p50 {p50:7.2f}  p90 {p90:7.2f}  p99 {p99:7.2f}  max {ms.max():8.2f} ms"


def episodes(t_s: np.ndarray, ms: np.ndarray, above: float, bin_s: float = 0.01) -> list[tuple[float, float, float, int]]:
    """(start s, length s, worst ms, samples above) of each run of `bin_s` bins whose worst latency
    is above `above`, bins less than three apart joined."""
    bins = (t_s / bin_s).astype(int)
    worst = np.zeros(bins.max() + 1)
    np.maximum.at(worst, bins, ms)
    hot = np.flatnonzero(worst > above)
    if not len(hot):
        return []
    out = []
    for run in np.split(hot, np.flatnonzero(np.diff(hot) > 2) + 1):
        inside = (bins >= run[0]) & (bins <= run[-1])
        out.append((run[0] * bin_s, (run[-1] - run[0] + 1) * bin_s, float(worst[run].max()), int((ms[inside] > above).sum())))
    return out


def stall_events(folder: Path, t0_ns: int) -> list[tuple[float, str, str, float]]:
    """(seconds after `t0_ns`, process, "late" or "gc<generation>", ms) from benchmarks/stallwatch.py's logs."""
    out = []
    for log in sorted(folder.glob("*.log")):
        for line in log.read_text().splitlines():
            ns, kind, ms = line.split()
            out.append(((int(ns) - t0_ns) / 1e9, log.stem, kind, float(ms)))
    return sorted(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("series", help="the .npz file of `benchmarks/pipeline.py --series`")
    ap.add_argument("--above", type=float, default=30.0, help="latency (ms) that makes a stretch of the tail (30)")
    ap.add_argument("--episodes", type=int, default=20, help="stretches to list, worst first (20)")
    ap.add_argument("--stalls", type=Path, metavar="DIR", help="the stall logs of `pipeline.py --stalls DIR`")
    ap.add_argument("--stall-ms", type=float, default=10.0, help="stall events listed from this long (10 ms)")
    args = ap.parse_args()
    d = np.load(args.series)
    obs_ms = (d["recv_ns"] - d["host_ns"]) / 1e6
    t0 = d["host_ns"].min()
    print(f"observations, host arrival → subscriber: {percentiles(obs_ms)}")
    for i, name in enumerate(d["devices"]):
        sel = d["device"] == i
        if sel.any():
            print(f"  {name!s:<10} {percentiles(obs_ms[sel])}")
    if "point_t_ns" in d.files and len(d["point_t_ns"]):
        pt_ms = (d["point_recv_ns"] - d["point_t_ns"]) / 1e6
        print(f"tracked points, t_ns → subscriber: {percentiles(pt_ms)}")
        for i, name in enumerate(d["targets"]):
            sel = d["point_target"] == i
            if sel.any():
                print(f"  {name!s:<10} {percentiles(pt_ms[sel])}")
    eps = episodes((d["host_ns"] - t0) / 1e9, obs_ms, args.above)
    over = int((obs_ms > args.above).sum())
    print(f"observations above {args.above:g} ms: {over} ({100.0 * over / len(obs_ms):.2f} %), in {len(eps)} stretch(es)")
    stalls = stall_events(args.stalls, int(t0)) if args.stalls else []
    for start, length, worst, n in sorted(eps, key=lambda e: -e[3])[: args.episodes]:
        print(f"  at {start:7.2f} s for {1e3 * length:5.0f} ms: worst {worst:7.1f} ms, {n} observation(s) above")
        for t, proc, kind, ms in stalls:
            if start - 1.0 <= t <= start + length + 0.3 and ms >= args.stall_ms:
                print(f"      {t:7.2f} s  {proc:<10} {kind:<5} {ms:7.1f} ms")


if __name__ == "__main__":
    main()
