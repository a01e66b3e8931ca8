"""`lvmd view` at full workshop rates (issue 14 item 4): `lvmd sim --scenario workshop-full`, an
acquisition and a fusion node (`lvmd run --role acquire|fuse`, every target tracked, a point per
update) and `lvmd view`, each its own process; then viewers connect to /events and read.

Prints, per phase (0, 1, then 5 viewers): the view's CPU (% of one core, from /proc), the points
per second that reach the view and that each viewer gets (the decimation), frames and bytes per
second per viewer, and the view's CPU as a ratio to the no-viewer phase of the same run.

Viewers are HTTP readers of the event stream (they parse every frame's JSON, as a page does);
`--browsers` makes them headless chromium pages instead (Debian's /usr/bin/chromium, playwright).

    .venv/bin/python benchmarks/view_load.py [--seconds 20] [--viewers 1,5] [--browsers]
"""

from __future__ import annotations

import argparse
import http.client
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.pipeline import cpu_s, lvmd  # noqa: E402
from lvmd.procs import free_port, stop_group  # noqa: E402


class Reader(threading.Thread):
    """One viewer at the HTTP level: reads /events, counts frames, bytes and points."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port, self.frames, self.bytes, self.points, self.stop = port, 0, 0, 0, False

    def run(self) -> None:
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=10)
        c.request("GET", "/events")
        r = c.getresponse()
        while not self.stop:
            line = r.fp.readline()
            if not line:
                break
            self.bytes += len(line)
            if line.startswith(b"data: "):
                obj = json.loads(line[6:])
                if obj.get("type") == "frame":
                    self.frames += 1
                    self.points += len(obj.get("points") or {})
        c.close()


def state(port: int) -> dict:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("GET", "/api/state")
    s = json.loads(c.getresponse().read())
    c.close()
    return s


def counts(readers: list) -> list[tuple[float, float, float]]:
    """(frames, bytes, points) so far of each viewer: a Reader's, or a page's own (bytes unknown)."""
    out = []
    for r in readers:
        if isinstance(r, Reader):
            out.append((r.frames, r.bytes, r.points))
        else:
            out.append((r.evaluate("lvmdView.frames"), float("nan"), float("nan")))
    return out


def phase(view_pid: int, port: int, seconds: float, readers: list) -> dict:
    s0, c0, t0 = state(port), cpu_s(view_pid), time.monotonic()
    r0 = counts(readers)
    time.sleep(seconds)
    s1, c1, t1 = state(port), cpu_s(view_pid), time.monotonic()
    r1 = counts(readers)
    dt = t1 - t0
    per = [((a1 - a) / dt, (b1 - b) / dt, (p1 - p) / dt) for (a, b, p), (a1, b1, p1) in zip(r0, r1)]
    return {
        "viewers": len(readers),
        "cpu_percent": 100.0 * (c1 - c0) / dt,
        "points_in_per_s": (s1["counters"]["points"] - s0["counters"]["points"]) / dt,
        "samples_in_per_s": (s1["counters"]["point_samples"] - s0["counters"]["point_samples"]) / dt,
        "dropped_slow": s1["server"]["dropped_slow"],
        "per_viewer": per,
    }


def browsers(url: str, n: int):
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    b = pw.chromium.launch(executable_path="/usr/bin/chromium", args=[
        "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-background-networking"])
    pages = [b.new_page() for _ in range(n)]
    for p in pages:
        p.goto(url, wait_until="commit", timeout=120_000)  # a saturated host loads slowly
    t_end = time.monotonic() + 120  # polled from here: the page's CSP forbids wait_for_function's eval
    while time.monotonic() < t_end and not all(p.evaluate("!!window.lvmdView && lvmdView.states > 0") for p in pages):
        time.sleep(0.5)
    return pw, b, pages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="each phase's window (default 20 s)")
    ap.add_argument("--warmup", type=float, default=15.0)
    ap.add_argument("--viewers", default="1,5", help="viewer counts after the no-viewer phase (default 1,5)")
    ap.add_argument("--rate-hz", type=float, default=30.0, help="lvmd view --rate-hz (default 30)")
    ap.add_argument("--browsers", action="store_true", help="viewers are headless chromium pages")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="lvmd-view-load-"))
    ep, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    site = work / "site.toml"
    procs = {"sim": lvmd("sim", "--scenario", "workshop-full", "--site-out", str(site), "--dir", str(work),
                         "--zenoh", ep, log=work / "sim.log")}
    try:
        while not site.exists():
            time.sleep(0.1)
        import tomllib

        from lvmd.tables import dump_site_toml
        doc = tomllib.loads(site.read_text())
        doc.setdefault("fusion", {})["mode"] = "dynamic"
        bench = work / "site-bench.toml"
        bench.write_text(dump_site_toml(doc, "benchmarks/view_load.py: workshop-full, every target tracked"))
        procs["acquire"] = lvmd("run", "--site", str(bench), "--role", "acquire", log=work / "acq.log")
        procs["fuse"] = lvmd("run", "--site", str(bench), "--role", "fuse", "--connect", ep, "--point-wire", "batch",
                             log=work / "fuse.log")
        procs["view"] = lvmd("view", "--connect", ep, "--listen", f"127.0.0.1:{port}", "--rate-hz",
                             str(args.rate_hz), log=work / "view.log")
        time.sleep(args.warmup)
        results = [phase(procs["view"].pid, port, args.seconds, [])]
        for n in [int(v) for v in args.viewers.split(",")]:
            if args.browsers:
                pw, b, pages = browsers(f"http://127.0.0.1:{port}/", n)
                time.sleep(3)
                res = phase(procs["view"].pid, port, args.seconds, pages)
                b.close()
                pw.stop()
            else:
                readers = [Reader(port) for _ in range(n)]
                for r in readers:
                    r.start()
                time.sleep(2)
                res = phase(procs["view"].pid, port, args.seconds, readers)
                for r in readers:
                    r.stop = True
            results.append(res)
        base = results[0]["cpu_percent"]
        kind = "chromium pages" if args.browsers else "HTTP readers"
        print(f"lvmd view at workshop-full, frames ≤ {args.rate_hz:g} Hz, viewers: {kind}, {args.seconds:g} s each")
        print(f"{'viewers':>7} {'view CPU %':>10} {'× none':>7} {'points in/s':>11} {'samples/s':>9} "
              f"{'frames/s/viewer':>15} {'points/s/viewer':>15} {'kB/s/viewer':>11} {'dropped':>7}")
        for r in results:
            per = r["per_viewer"]
            f = sum(p[0] for p in per) / len(per) if per else float("nan")
            b = sum(p[1] for p in per) / len(per) / 1000 if per else float("nan")
            p = sum(p[2] for p in per) / len(per) if per else float("nan")
            print(f"{r['viewers']:>7} {r['cpu_percent']:>10.1f} {r['cpu_percent'] / base:>7.2f} "
                  f"{r['points_in_per_s']:>11.0f} {r['samples_in_per_s']:>9.0f} {f:>15.1f} {p:>15.1f} {b:>11.1f} "
                  f"{r['dropped_slow']:>7}")
    finally:
        for p in procs.values():
            stop_group(p)


if __name__ == "__main__":
    main()
