"""The floor of benchmarks/pipeline.py (issue 13 item 4): a bare zenoh publisher and subscriber in
Python, each its own process on loopback, moving `rate` samples a second of `size` bytes for
`seconds`, with the subscriber counting what arrives. What the same transport costs with no lvmd
in it: CPU µs per sample of the publisher and of the subscriber.

    .venv/bin/python benchmarks/floor.py --rate 2000 --size 340 [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lvmd.procs import free_port, stop_group  # noqa: E402


_CONFIG = """
import json, sys, time, zenoh
def session(listen=None, connect=None):
    c = {{"mode": "peer", "scouting": {{"multicast": {{"enabled": False}}}}}}
    c["listen"] = {{"endpoints": [listen] if listen else []}}
    if connect:
        c["connect"] = {{"endpoints": [connect]}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(c)))
"""

PUBLISHER = _CONFIG + """
s = session(listen={ep!r})
pub = s.declare_publisher("floor/x", congestion_control=zenoh.CongestionControl.BLOCK)
payload = bytes({size})
time.sleep({settle})
period, n, t0, c0 = 1.0 / {rate}, 0, time.monotonic(), time.process_time()
while n < {count}:
    due = t0 + n * period
    now = time.monotonic()
    if due > now:
        time.sleep(due - now)
    k = min({count} - n, max(1, int((time.monotonic() - due) / period) + 1))  # catch up in a burst
    for _ in range(k):
        pub.put(payload)
    n += k
cpu = time.process_time() - c0
open({out!r}, "w").write(json.dumps({{"cpu_s": cpu, "elapsed_s": time.monotonic() - t0}}))
time.sleep(1.0)
s.close()
"""

SUBSCRIBER = _CONFIG + """
s = session(connect={ep!r})
got = [0, 0, None]
def cb(sample):
    if got[2] is None:
        got[2] = time.process_time()
    got[0] += 1
    got[1] += len(sample.payload.to_bytes())
sub = s.declare_subscriber("floor/x", cb)
t_end = time.monotonic() + {timeout}
while got[0] < {count} and time.monotonic() < t_end:
    time.sleep(0.01)
cpu = time.process_time() - (got[2] or time.process_time())
open({out!r}, "w").write(json.dumps({{"samples": got[0], "bytes": got[1], "cpu_s": cpu}}))
s.close()
"""


def floor(rate: float, size: int, seconds: float = 10.0, settle: float = 2.0) -> dict:
    """CPU µs per sample of a bare publisher and subscriber moving `rate` samples/s of `size` bytes,
    each measured by the process itself over its sending or receiving window (process CPU time:
    every thread, zenoh's own included; interpreter start and zenoh set-up excluded)."""
    count = max(1, int(rate * seconds))
    ep = f"tcp/127.0.0.1:{free_port()}"
    work = Path(tempfile.mkdtemp(prefix="lvmd-floor-"))
    code = dict(ep=ep, size=int(size), rate=float(rate), count=count, settle=settle, out=str(work / "pub.json"))
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER.format(**code)], start_new_session=True)
    time.sleep(0.5)
    sub_code = SUBSCRIBER.format(ep=ep, count=count, timeout=seconds + settle + 30, out=str(work / "sub.json"))
    sub = subprocess.Popen([sys.executable, "-c", sub_code], start_new_session=True)
    try:
        sub.wait(timeout=seconds + settle + 60)
        pub.wait(timeout=10)
        p, r = json.loads((work / "pub.json").read_text()), json.loads((work / "sub.json").read_text())
    finally:
        stop_group(pub)
        stop_group(sub)
    n = max(r["samples"], 1)
    return {
        "rate": rate,
        "size": size,
        "samples": r["samples"],
        "lost": count - r["samples"],
        "elapsed_s": p["elapsed_s"],
        "pub_us_per_sample": 1e6 * p["cpu_s"] / n,
        "sub_us_per_sample": 1e6 * r["cpu_s"] / n,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, required=True, help="samples per second")
    ap.add_argument("--size", type=int, required=True, help="bytes per sample")
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    print(json.dumps(floor(args.rate, args.size, args.seconds)))


if __name__ == "__main__":
    main()
