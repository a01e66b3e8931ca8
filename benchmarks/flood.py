"""Bad input at rate (issue 16 §5): a peer floods one `obs/` key of a running site with malformed
samples while the site measures, and this measures what the fusion loop makes of it.

Processes: `lvmd sim` (MScMS-I), `lvmd run`, a flooder and this script's subscriber, all on a
free loopback port (multicast scouting off). Phases: `--before` seconds quiet, `--seconds` of
flood, `--after` seconds quiet. The flooder cycles through empty samples, truncated JSON, deep
nesting, NaN, a negative covariance, an unknown sensor and random bytes, as fast as it can (or at
`--rate`), on the key of a real sensor (`obs/us-01`), so valid samples share the key.

Prints, per phase: points/s and diag events/s by event; the flood's achieved rate; the time from
the flood's end to the first point after it; the fusion loop's counters. `--json FILE` writes
the figures (tests/e2e/test_flood.py runs a short flood and asserts on them).

    python benchmarks/flood.py [--seconds 10] [--rate 0] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lvmd.procs import free_port, stop_group  # noqa: E402

FLOOD_KEY_SENSOR = "us-01"


def bad_samples(site: str) -> list[bytes]:
    """The malformed kinds of the issue, each a few variants."""
    good = {"schema": "lvm.obs/1", "site": site, "sensor": FLOOD_KEY_SENSOR, "target": "A",
            "t_ns": time.time_ns(), "seq": 1, "kind": "distance", "d": 2.0, "cov": [[1e-6]], "raw": {}}
    text = json.dumps(good)
    rng = random.Random(5)
    return [b"", text[: len(text) // 2].encode(), text[:-1].encode(), b"[" * 5000, b'{"a":' * 400 + b"1" + b"}" * 400,
            text.replace('"d": 2.0', '"d": NaN').encode(), json.dumps({**good, "cov": [[-1e-6]]}).encode(),
            json.dumps({**good, "sensor": "nobody"}).encode(), rng.randbytes(40), rng.randbytes(200)]


def flooder_main(endpoint: str, site: str, seconds: float, rate: float, out: str) -> None:
    """Run in a child process: publish bad samples for `seconds`; write how many to `out`."""
    import zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    # a publisher of lvm.obs/1 says so (docs/wire-format.md), or lvmd's fusion does not read obs/*:
    # this flood is a foreign driver gone wrong, not a sample nobody listens to
    token = session.liveliness().declare_token(f"lvm/@v1/{site}/obsjson/flooder")
    time.sleep(0.5)  # the fusion node's subscription on obs/* is up
    pub = session.declare_publisher(f"lvm/@v1/{site}/obs/{FLOOD_KEY_SENSOR}")
    samples = bad_samples(site)
    n = 0
    t0 = time.monotonic()
    t_end = t0 + seconds
    while (now := time.monotonic()) < t_end:
        pub.put(samples[n % len(samples)])
        n += 1
        if rate and n % 100 == 0:
            ahead = n / rate - (now - t0)
            if ahead > 0:
                time.sleep(ahead)
    Path(out).write_text(json.dumps({"sent": n, "seconds": time.monotonic() - t0}))
    token.undeclare()
    session.close()


def lvmd(*args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lvmd.cli", *args], stdout=open(log, "w"),
                            stderr=subprocess.STDOUT, start_new_session=True, cwd=ROOT)


class Subscriber:
    """Times of points (verdict any) and diag events (by event) arriving from the site."""

    def __init__(self, endpoint: str, site: str) -> None:
        import zenoh
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        deadline = time.monotonic() + 30
        while True:                               # the daemon may not be listening yet
            try:
                self.session = zenoh.open(conf)
                break
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.points: list[float] = []
        self.diags: list[tuple[float, str]] = []
        self.status: dict = {}
        self._lock = threading.Lock()
        self.subs = [
            self.session.declare_subscriber(f"lvm/@v1/{site}/point/**", self._point),
            self.session.declare_subscriber(f"lvm/@v1/{site}/diag/**", self._diag),
            self.session.declare_subscriber(f"lvm/@v1/{site}/status/fusion", self._status),
        ]

    def _point(self, s) -> None:
        with self._lock:
            self.points.append(time.monotonic())

    def _diag(self, s) -> None:
        try:
            ev = json.loads(s.payload.to_bytes()).get("event", "?")
        except ValueError:
            ev = "?"
        with self._lock:
            self.diags.append((time.monotonic(), ev))

    def _status(self, s) -> None:
        self.status = json.loads(s.payload.to_bytes())

    def close(self) -> None:
        self.session.close()


def _phase(sub: Subscriber, t0: float, t1: float) -> dict:
    with sub._lock:
        pts = [t for t in sub.points if t0 <= t < t1]
        dg = Counter(ev for t, ev in sub.diags if t0 <= t < t1)
    span = max(t1 - t0, 1e-9)
    return {"seconds": round(span, 2), "points_per_s": round(len(pts) / span, 2),
            "diag_per_s": {k: round(v / span, 1) for k, v in sorted(dg.items())}, "diag_events": sum(dg.values())}


def run(seconds: float, before: float, after: float, rate: float, keep: bool = False) -> dict:
    work = Path(tempfile.mkdtemp(prefix="lvmd-flood-"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    site_path = work / "site.toml"
    procs = {"sim": lvmd("sim", "--scenario", "mscms1", "--site-out", str(site_path), "--dir", str(work),
                         "--zenoh", ep, log=work / "sim.log")}
    sub = None
    try:
        t_end = time.monotonic() + 30
        while not site_path.exists():
            if procs["sim"].poll() is not None or time.monotonic() > t_end:
                raise SystemExit(f"the simulator did not start: {(work / 'sim.log').read_text()[-2000:]}")
            time.sleep(0.1)
        procs["daemon"] = lvmd("run", "--site", str(site_path), log=work / "daemon.log")
        sub = Subscriber(ep, "mscms1")
        t_end = time.monotonic() + 30
        while not sub.points:                       # the site measures
            if procs["daemon"].poll() is not None or time.monotonic() > t_end:
                raise SystemExit(f"no points: {(work / 'daemon.log').read_text()[-2000:]}")
            time.sleep(0.1)
        t_quiet = time.monotonic()
        time.sleep(before)
        out = work / "flood.json"
        t_flood = time.monotonic()
        procs["flood"] = subprocess.Popen(
            [sys.executable, __file__, "--flooder", ep, str(seconds), str(rate), str(out)],
            start_new_session=True, cwd=ROOT)
        procs["flood"].wait(seconds + 60)
        t_flood_end = time.monotonic()
        time.sleep(after)
        t_stop = time.monotonic()
        sent = json.loads(out.read_text())
        with sub._lock:
            first_after = next((t for t in sub.points if t >= t_flood_end), math.inf)
        result = {
            "flood": {"sent": sent["sent"], "rate_per_s": round(sent["sent"] / sent["seconds"])},
            "before": _phase(sub, t_quiet, t_flood), "during": _phase(sub, t_flood + 0.5, t_flood_end),
            "after": _phase(sub, t_flood_end, t_stop),
            "first_point_after_s": round(first_after - t_flood_end, 3),
            "fusion_counters": sub.status.get("counters", {}),
        }
        return result
    finally:
        if sub is not None:
            sub.close()
        for p in procs.values():
            stop_group(p)
        if not keep:
            import shutil
            shutil.rmtree(work, ignore_errors=True)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--flooder":
        ep, seconds, rate, out = sys.argv[2:6]
        flooder_main(ep, "mscms1", float(seconds), float(rate), out)
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="flood duration (default 10)")
    ap.add_argument("--before", type=float, default=5.0, help="quiet seconds before (default 5)")
    ap.add_argument("--after", type=float, default=5.0, help="quiet seconds after (default 5)")
    ap.add_argument("--rate", type=float, default=0.0, help="samples/s (default 0: as fast as it can)")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--keep", action="store_true", help="keep the work directory (logs)")
    args = ap.parse_args()
    r = run(args.seconds, args.before, args.after, args.rate, args.keep)
    print(f"flood: {r['flood']['sent']:,} bad samples at {r['flood']['rate_per_s']:,}/s on obs/{FLOOD_KEY_SENSOR}")
    for ph in ("before", "during", "after"):
        p = r[ph]
        print(f"{ph:>7}: {p['points_per_s']:6.2f} points/s, {p['diag_events']:7d} diag events "
              f"{json.dumps(p['diag_per_s'])}")
    print(f"first point after the flood: {r['first_point_after_s']} s")
    print(f"fusion counters: {json.dumps(r['fusion_counters'])}")
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1))


if __name__ == "__main__":
    main()
