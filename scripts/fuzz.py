"""Fuzz campaign (issue 16 §4): every framer/parser and wire decoder fed N inputs each.

Inputs are mutations of the golden sessions' real bytes (tests/data/golden: bit flips,
truncations, splices, repeats, insertions) and random bytes. Each input goes through the same
entry point the daemon uses (a driver's byte handler with a framer that persists across inputs,
so state-dependent growth shows), and may end only in the error that entry point is allowed to
raise (the ones the daemon counts and reports). Reported per parser: inputs, time, exceptions
(with the first input that raised each), hangs (an input over --time-limit seconds), memory
growth (RSS after the first 10 % against the end) and observations with non-finite values.

    python scripts/fuzz.py --frames 1000000 --parser all [--seed 1] [--time-limit 1.0]

Exit status 1 if anything was found. CI runs a short budget of it (tests/unit/lvmd/test_fuzz_campaign.py).
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import os
import random
import signal
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.cia410 import CiA410Driver  # noqa: E402
from drivers.cricket import CricketDriver, LineFramer  # noqa: E402
from drivers.emscon import EmsconDriver, PacketFramer  # noqa: E402
from drivers.geocom import GeoComError, parse_reply  # noqa: E402
from drivers.recording import RecordingError, chunk_bytes, read_recording  # noqa: E402
from drivers.mm7 import MM7Driver  # noqa: E402
from drivers.pixart import decode_extended  # noqa: E402
from drivers.pixart_serial import FrameFramer  # noqa: E402
from drivers.rlat_can import RlatCanDriver  # noqa: E402
from drivers.wiimote import WiimoteDriver, ir_blobs  # noqa: E402
from lvmd.errors import SiteError, WireError  # noqa: E402
from lvmd.model import FusedPoint, Observation  # noqa: E402
from lvmd.siteload import load_site, site_from_document  # noqa: E402

GOLDEN = ROOT / "tests" / "data" / "golden"


class Hang(Exception):
    """An input that took longer than the time limit."""


class NullLink:
    """A DeviceLink that keeps only what the campaign checks: observations with bad numbers."""

    def __init__(self) -> None:
        self.bad_obs = 0
        self.obs = 0

    def observation(self, obs) -> None:
        self.obs += 1
        if not (np.all(np.isfinite(obs.vector())) and np.all(np.isfinite(obs.cov))):
            self.bad_obs += 1

    def diag(self, event, **fields) -> None: ...
    def connected(self, up, reason="") -> None: ...
    def count(self, counter, n=1) -> None: ...


@dataclass
class Target:
    """One parser under fuzz: `feed(data)` runs an input; `allowed` are the errors it may raise."""

    name: str
    seeds: list[bytes]
    feed: Callable[[bytes], None]
    allowed: tuple[type[BaseException], ...] = ()
    link: NullLink | None = None
    sizes: Callable[[], int] = lambda: 0     # bytes the target buffers (must stay bounded)


# --- seeds from the golden sessions ----------------------------------------------------------
def _golden_events() -> dict[str, tuple[str, list[dict]]]:
    """device id → (driver name, recorded events) over every golden session."""
    out: dict[str, tuple[str, list[dict]]] = {}
    for d in sorted(p for p in GOLDEN.iterdir() if p.is_dir()):
        for f in sorted(d.glob("*.rec.jsonl*")):
            text = gzip.decompress(f.read_bytes()).decode() if f.suffix == ".gz" else f.read_text()
            header, events = read_recording(str(f), io.StringIO(text))
            key = f"{d.name}/{header['device']}"
            out[key] = (header["driver"], events)
    return out


def _rx(events, driver: str) -> list:
    if driver in ("cia410", "mm7", "rlat-can"):
        return [(e["can"]["id"], bytes.fromhex(e["can"]["data"])) for e in events if e["ev"] == "rx" and "can" in e]
    return [chunk_bytes(e) for e in events if e["ev"] == "rx" and "can" not in e]


def _can_bytes(frames) -> list[bytes]:
    """CAN frames as 2 id bytes + 8 data bytes (zero-padded), so one mutator serves bytes and frames;
    seeds are runs of 1–8 consecutive recorded frames (a pulse pair, a multi-frame reading)."""
    flat = [cid.to_bytes(2, "big") + data.ljust(8, b"\0") for cid, data in frames]
    rng = random.Random(0)
    out = []
    for i in range(0, len(flat), 4):
        out.append(b"".join(flat[i:i + rng.randint(1, 8)]))
    return out


def _feed_can(drv, data: bytes) -> None:
    """An input as CAN frames of 2 id bytes + 8 data bytes (a run of seeds is a run of frames); a
    ValueError is what the CAN loop counts as a bad frame, so it ends only that frame."""
    for i in range(0, max(len(data), 1), 10):
        chunk = data[i:i + 10]
        cid = int.from_bytes(chunk[:2].ljust(2, b"\0"), "big") & 0x7FF
        try:
            drv.handle(can.Message(arbitration_id=cid, data=chunk[2:10], is_extended_id=False), 1)
        except ValueError:
            pass


def targets() -> list[Target]:
    ev = _golden_events()
    by_driver: dict[str, list] = {}
    for _, (drv, events) in sorted(ev.items()):
        by_driver.setdefault(drv, []).extend(_rx(events, drv))
    mscms1 = load_site(GOLDEN / "mscms1" / "site.toml")
    workshop = load_site(GOLDEN / "workshop" / "site.toml")
    out: list[Target] = []

    link = NullLink()
    cricket = CricketDriver(mscms1.devices["cricket-A"], mscms1, link)
    lf = LineFramer()
    out.append(Target("cricket", by_driver["cricket"], lambda b: cricket.handle_bytes(b, lf, 1), (), link,
                      lambda: len(lf._buf)))

    gf = LineFramer(1024)

    def geocom(b: bytes) -> None:
        for line in gf.feed(b):
            try:
                parse_reply(line)
            except GeoComError:
                pass
    out.append(Target("geocom", by_driver["geocom"], geocom, (), None, lambda: len(gf._buf)))

    link = NullLink()
    em = EmsconDriver(workshop.devices["emscon-1"], workshop, link)
    pf = PacketFramer()

    def emscon(b: bytes, link=link) -> None:
        for p in pf.feed(b):
            kind, m = em.handle(p, 1)
            if kind == "meas":
                link.observation(em.observation(m, 1))
    out.append(Target("emscon", by_driver["emscon"], emscon, (), link, lambda: pf.buffered))

    for name, cls, dev in (("cia410", CiA410Driver, "cia410-1"), ("mm7", MM7Driver, "mm7-1"),
                           ("rlat-can", RlatCanDriver, "rlat-1")):
        link = NullLink()
        drv = cls(workshop.devices[dev], workshop, link)
        out.append(Target(name, _can_bytes(by_driver[name]), lambda b, drv=drv: _feed_can(drv, b), (), link))

    link = NullLink()
    wii = WiimoteDriver(workshop.devices["wii-01"], workshop, link)
    half: dict = {}

    def wiimote(b: bytes, link=link) -> None:
        blobs = ir_blobs(b, half)
        if blobs is not None:
            for o in wii.observations(blobs, 1):
                link.observation(o)
    out.append(Target("wiimote", by_driver["wiimote"], wiimote, (ValueError,), link))   # ValueError: bad_report

    link = NullLink()
    pix = WiimoteDriver(workshop.devices["wii-02"], workshop, link)
    ff = FrameFramer()

    def pixart(b: bytes, link=link) -> None:
        for _, _, blobs in ff.feed(b):
            for o in pix.observations(decode_extended(blobs), 1):
                link.observation(o)
    out.append(Target("pixart-serial", by_driver["pixart-serial"], pixart, (), link, lambda: len(ff._buf)))

    # --- wire decoders ---------------------------------------------------------------------------
    points = [line.encode() for d in GOLDEN.iterdir() if d.is_dir()
              for line in (d / "expected_points.jsonl").read_text().splitlines()]
    obs = _observation_seeds(mscms1)
    out.append(Target("lvm.obs", obs, lambda b: Observation.from_json(b), (WireError,)))
    out.append(Target("lvm.point", points, lambda b: FusedPoint.from_json(b), (WireError,)))
    site_json = [json.dumps(s.document).encode() for s in (mscms1, workshop)]

    def site(b: bytes) -> None:
        try:
            doc = json.loads(b)
        except (ValueError, RecursionError):
            return          # the bus's JSON reader refuses these before the site parser sees them
        site_from_document(doc, "fuzz")
    out.append(Target("site", site_json, site, (SiteError,)))
    rec_text = (GOLDEN / "mscms1" / "cricket-A.rec.jsonl").read_bytes()
    header, body = rec_text.split(b"\n", 1)
    chunks = [header + b"\n" + b"\n".join(body.split(b"\n")[i:i + 3]) for i in range(0, 60, 3)]

    def recording(b: bytes) -> None:
        read_recording("fuzz.rec.jsonl", io.StringIO(b.decode("utf-8", "replace")))
    out.append(Target("lvm.rec", chunks, recording, (RecordingError,)))
    return out


def _observation_seeds(site) -> list[bytes]:
    """lvm.obs/1 lines made by the Cricket driver from the simulator's world (every field used)."""
    from sims.cricket import mscms1_world
    link = type("L", (NullLink,), {})()
    kept: list[bytes] = []
    link.observation = lambda o: kept.append(o.to_json().encode())
    drv = CricketDriver(site.devices["cricket-A"], site, link)
    framer = LineFramer()
    for r in mscms1_world(seed=3).advance(3.0):
        if r.listener == "cricket-A":
            drv.handle_bytes(r.line, framer, int(r.t * 1e9))
    return kept[:200]


# --- mutations ----------------------------------------------------------------------------------
def mutate(rng: random.Random, seeds: list[bytes]) -> bytes:
    """One input: a real chunk mutated (bit flips, truncation, splice, repeat, insertion), a run
    of several real chunks, or random bytes."""
    r = rng.random()
    if r < 0.1 or not seeds:
        return rng.randbytes(rng.randint(0, 300))
    s = bytearray(rng.choice(seeds))
    if r < 0.2:
        return b"".join(rng.choice(seeds) for _ in range(rng.randint(2, 6)))
    for _ in range(rng.randint(1, 3)):
        op = rng.randrange(6)
        if op == 0 and s:                                    # bit flips
            for _ in range(rng.randint(1, 8)):
                i = rng.randrange(len(s))
                s[i] ^= 1 << rng.randrange(8)
        elif op == 1 and s:                                  # truncation (either end)
            cut = rng.randrange(len(s) + 1)
            s = s[:cut] if rng.random() < 0.5 else s[cut:]
        elif op == 2:                                        # splice with another seed
            o = rng.choice(seeds)
            s = s[:rng.randint(0, len(s))] + o[rng.randint(0, len(o)):]
        elif op == 3 and s:                                  # repeat a slice
            i = rng.randrange(len(s))
            j = rng.randint(i, min(len(s), i + 64))
            s = s[:j] + s[i:j] * rng.randint(1, 20) + s[j:]
        elif op == 4:                                        # insert random or boundary bytes
            i = rng.randint(0, len(s))
            ins = rng.choice([rng.randbytes(rng.randint(1, 16)), b"\xff" * 8, b"\x00" * 8, b"\r\n",
                              b"NaN", b"1e999", b"-0", b'"', b"[" * 50, b"9" * 40])
            s = s[:i] + ins + s[i:]
        elif op == 5 and s:                                  # overwrite a byte with an interesting one
            s[rng.randrange(len(s))] = rng.choice([0, 1, 0x7F, 0x80, 0xFF, 0x0A, 0x0D, 0x2C, 0x3A, 0x3D])
    return bytes(s)


# --- the campaign -------------------------------------------------------------------------------
def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@dataclass
class Report:
    name: str
    inputs: int = 0
    seconds: float = 0.0
    exceptions: Counter = field(default_factory=Counter)
    first: dict = field(default_factory=dict)
    hangs: int = 0
    bad_obs: int = 0
    obs: int = 0
    rss_growth: int = 0
    max_buffered: int = 0

    @property
    def findings(self) -> int:
        return sum(self.exceptions.values()) + self.hangs + self.bad_obs

    def to_dict(self) -> dict:
        return {"parser": self.name, "inputs": self.inputs, "seconds": round(self.seconds, 1),
                "exceptions": dict(self.exceptions), "first": self.first, "hangs": self.hangs,
                "non_finite_observations": self.bad_obs, "observations": self.obs,
                "rss_growth_bytes": self.rss_growth, "max_buffered_bytes": self.max_buffered}


def _alarm(signum, frame):  # noqa: ARG001
    raise Hang()


def run(t: Target, n: int, seed: int, time_limit: float, progress: bool) -> Report:
    rng = random.Random(f"{seed}:{t.name}")
    rep = Report(t.name)
    signal.signal(signal.SIGALRM, _alarm)
    t0 = time.perf_counter()
    rss0 = None
    for k in range(n):
        if k == n // 10:
            rss0 = _rss_bytes()
        data = mutate(rng, t.seeds)
        signal.setitimer(signal.ITIMER_REAL, time_limit)
        try:
            t.feed(data)
        except Hang:
            rep.hangs += 1
            rep.first.setdefault("hang", data.hex())
        except t.allowed:
            pass
        except Exception as e:  # noqa: BLE001 - that is what the campaign looks for
            key = f"{type(e).__name__} at {traceback.extract_tb(e.__traceback__)[-1].name}"
            rep.exceptions[key] += 1
            rep.first.setdefault(key, {"input": data.hex(), "error": str(e)[:200]})
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        rep.max_buffered = max(rep.max_buffered, t.sizes())
        if progress and k and k % 100_000 == 0:
            el = time.perf_counter() - t0
            print(f"  {t.name}: {k:,} inputs, {el:.0f} s, ≈ {el / k * (n - k):.0f} s left", file=sys.stderr)
    rep.inputs = n
    rep.seconds = time.perf_counter() - t0
    rep.rss_growth = _rss_bytes() - rss0 if rss0 is not None else 0
    if t.link is not None:
        rep.bad_obs, rep.obs = t.link.bad_obs, t.link.obs
    return rep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1_000_000, help="inputs per parser (default 10⁶)")
    ap.add_argument("--parser", default="all", help="a parser name, a comma-separated list, or all")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--time-limit", type=float, default=1.0, help="seconds one input may take (default 1)")
    ap.add_argument("--json", metavar="FILE", help="also write the reports as JSON")
    ap.add_argument("--list", action="store_true", help="list the parsers and exit")
    args = ap.parse_args(argv)
    all_targets = targets()
    if args.list:
        print("\n".join(f"{t.name}: {len(t.seeds)} seeds" for t in all_targets))
        return 0
    wanted = [t.name for t in all_targets] if args.parser == "all" else args.parser.split(",")
    unknown = sorted(set(wanted) - {t.name for t in all_targets})
    if unknown:
        print(f"fuzz: unknown parser(s) {', '.join(unknown)}; known: {', '.join(t.name for t in all_targets)}",
              file=sys.stderr)
        return 2
    reports = []
    print(f"{'parser':<14} {'inputs':>10} {'s':>6} {'exceptions':>10} {'hangs':>5} {'bad obs':>7} {'obs':>8} "
          f"{'RSS +kB':>8} {'max buf':>7}")
    for t in all_targets:
        if t.name not in wanted:
            continue
        r = run(t, args.frames, args.seed, args.time_limit, args.frames >= 200_000)
        reports.append(r)
        print(f"{r.name:<14} {r.inputs:>10,} {r.seconds:>6.0f} {sum(r.exceptions.values()):>10} {r.hangs:>5} "
              f"{r.bad_obs:>7} {r.obs:>8} {r.rss_growth / 1024:>8.0f} {r.max_buffered:>7}", flush=True)
        for key, first in r.first.items():
            print(f"    {key}: {first}")
    if args.json:
        Path(args.json).write_text(json.dumps([r.to_dict() for r in reports], indent=1))
    return 1 if any(r.findings for r in reports) else 0


if __name__ == "__main__":
    sys.exit(main())
