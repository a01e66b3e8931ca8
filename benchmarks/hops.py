"""Latency added by a zenoh router hop (issue 7): a publisher and a subscriber process exchange
time-stamped samples directly (peer to peer on loopback), through one `lvmd router` process, and
through one secured router (TLS, user/password, lvmd's access control), in the same run; prints
p50/p99 of each and the differences.

    .venv/bin/python benchmarks/hops.py [--rate 500] [--seconds 5]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lvmd.procs import free_port, stop_group  # noqa: E402

PEER = r"""
import json, sys, time
sys.path.insert(0, {root!r})
import numpy as np
from lvmd.bus import Bus
from lvmd.site import ZenohSettings
role, mode, listen, connect, rate, seconds, extra = {args!r}
bus = Bus("bench", ZenohSettings(mode=mode, listen=listen, connect=connect, **extra))
if role == "sub":
    lat = []
    bus.subscribe(bus.keys.obs("*"), lambda k, p: lat.append((time.time_ns() - json.loads(p)["t"]) / 1e6))
    time.sleep(seconds + 3)
    print(json.dumps({{"n": len(lat), "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99))}}))
else:
    time.sleep(1.5)
    for i in range(int(rate * seconds)):
        bus.put(bus.keys.obs("s"), json.dumps({{"t": time.time_ns(), "i": i}}))
        time.sleep(1 / rate)
    time.sleep(1)
bus.close()
"""



def pair(sub_cfg, pub_cfg, rate, seconds, sub_extra=None, pub_extra=None) -> dict:
    args = ("sub", *sub_cfg, rate, seconds, sub_extra or {})
    procs = [subprocess.Popen([sys.executable, "-c", PEER.format(root=str(ROOT), args=args)],
                              stdout=subprocess.PIPE, text=True)]
    time.sleep(1.0)
    args = ("pub", *pub_cfg, rate, seconds, pub_extra or {})
    procs.append(subprocess.Popen([sys.executable, "-c", PEER.format(root=str(ROOT), args=args)]))
    out, _ = procs[0].communicate(timeout=seconds + 30)
    procs[1].wait(10)
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    a = ap.parse_args()
    p = free_port()
    direct = pair(("peer", [f"tcp/127.0.0.1:{p}"], []), ("peer", [], [f"tcp/127.0.0.1:{p}"]), a.rate, a.seconds)
    r = free_port()
    router = subprocess.Popen([sys.executable, "-m", "lvmd.cli", "router", "--listen", f"tcp/127.0.0.1:{r}"],
                              stderr=subprocess.DEVNULL, start_new_session=True, cwd=ROOT)
    try:
        time.sleep(1.5)
        hop = pair(("client", [], [f"tcp/127.0.0.1:{r}"]), ("client", [], [f"tcp/127.0.0.1:{r}"]), a.rate, a.seconds)
    finally:
        stop_group(router)
    secured = secured_hop(a.rate, a.seconds)
    print(f"direct (peer to peer): n={direct['n']} p50 {direct['p50']:.3f} ms p99 {direct['p99']:.3f} ms")
    print(f"one router hop:        n={hop['n']} p50 {hop['p50']:.3f} ms p99 {hop['p99']:.3f} ms")
    print(f"one secured hop:       n={secured['n']} p50 {secured['p50']:.3f} ms p99 {secured['p99']:.3f} ms "
          "(TLS, user/password, access control)")
    print(f"added by the hop:      p50 {hop['p50'] - direct['p50']:+.3f} ms, p99 {hop['p99'] - direct['p99']:+.3f} ms")
    print(f"added by secured hop:  p50 {secured['p50'] - direct['p50']:+.3f} ms, "
          f"p99 {secured['p99'] - direct['p99']:+.3f} ms")


def secured_hop(rate: float, seconds: float) -> dict:
    import tempfile

    from lvmd.security import make_certs
    d = Path(tempfile.mkdtemp(prefix="lvmd-hops-"))
    make_certs(str(d / "pki"), ["router"])
    (d / "users.txt").write_text("acq:acq-pw\nviewer:viewer-pw\n")
    (d / "roles.toml").write_text('acquire = ["acq"]\nobserve = ["viewer"]\n')
    for u in ("acq", "viewer"):
        (d / f"{u}.pw").write_text(f"{u}-pw\n")
    r = free_port()
    router = subprocess.Popen([sys.executable, "-m", "lvmd.cli", "router", "--listen", f"tls/localhost:{r}",
                               "--tls", str(d / "pki"), "--users", str(d / "users.txt"), "--acl",
                               str(d / "roles.toml"), "--site", "bench"],
                              stderr=subprocess.DEVNULL, start_new_session=True, cwd=ROOT)
    ep = [f"tls/localhost:{r}"]
    tls = {"root_ca": str(d / "pki/ca.pem")}
    try:
        time.sleep(1.5)
        return pair(("client", [], ep), ("client", [], ep), rate, seconds,
                    {"tls": tls, "user": "viewer", "password_file": str(d / "viewer.pw")},
                    {"tls": tls, "user": "acq", "password_file": str(d / "acq.pw")})
    finally:
        stop_group(router)


if __name__ == "__main__":
    main()
