"""What a demo's probe tips look like against the simulator's truth (issue 34 item 6): the share of
tips accepted, the share of the accepted inside their 3σ ellipsoid (d² = eᵀΣ⁻¹e ≤ χ²₃(0.9973)),
their median error, and what the rejected failed, split by whether the probe was moving.

Processes: `lvmd sim --scenario S` and `lvmd run` on its site (its `[fusion]` as written, or forced
to epoch or dynamic mode), zenoh on a free loopback port, and this script's subscriber to the
tips' points and truth. The truth of a tip at its `t_ns` is interpolated between the two truth
samples around it (the simulators publish it at 10 Hz or more; a tip with no truth within
0.25 s on either side is not judged).

    .venv/bin/python benchmarks/demo_verdicts.py [--scenario workshop] [--seconds 45] [--mode site|epoch|dynamic]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
import tomllib
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lvmd.bus import Bus, client_settings  # noqa: E402
from lvmd.model import FusedPoint  # noqa: E402
from lvmd.procs import free_port, stop_group  # noqa: E402
from lvmd.tables import dump_site_toml  # noqa: E402
from tests.support.procs import start_lvmd  # noqa: E402

#: χ²₃ at 0.9973 (the 3σ of a normal law, in three dimensions)
D2_3SIGMA = 14.16
TRUTH_GAP_S = 0.25


def _site(path: Path, mode: str, fusion_set: dict[str, float]) -> Path:
    doc = tomllib.loads(path.read_text())
    if mode == "site" and not fusion_set:
        return path
    probe_targets = sorted({t for p in doc.get("probe", []) for t in p["targets"]})
    fusion = doc.setdefault("fusion", {})
    if mode != "site":
        fusion.pop("targets", None)
        fusion["mode"] = "epoch"
    if mode == "dynamic":
        fusion["targets"] = {t: "dynamic" for t in probe_targets}
    fusion.update(fusion_set)
    out = path.with_name(f"site-{mode}.toml")
    out.write_text(dump_site_toml(doc, f"benchmarks/demo_verdicts.py: {path.name} in {mode} mode"))
    return out


def truth_at(truth: list[tuple[int, np.ndarray, bool]], t_ns: int) -> tuple[np.ndarray, bool] | None:
    """The truth interpolated at t_ns between its neighbours, and whether the probe moved then."""
    ts = np.array([t for t, _, _ in truth])
    k = int(np.searchsorted(ts, t_ns))
    if k == 0 or k >= len(ts) or (ts[k] - t_ns) > TRUTH_GAP_S * 1e9 or (t_ns - ts[k - 1]) > TRUTH_GAP_S * 1e9:
        return None
    (t0, x0, m0), (t1, x1, m1) = truth[k - 1], truth[k]
    f = (t_ns - t0) / max(t1 - t0, 1)
    return x0 + f * (x1 - x0), bool(m0 or m1)


def judge(tips: list[FusedPoint], truth: list[tuple[int, np.ndarray, bool]]) -> dict:
    """The figures of the module docstring, for all tips and split by moving/still."""
    truth = sorted(truth, key=lambda r: r[0])
    rows = []
    for p in tips:
        at = truth_at(truth, p.t_ns)
        if at is None:
            continue
        x_true, moving = at
        failed = [c.name for c in p.checks if not c.passed and "warning only" not in c.detail]
        if p.x is None:
            rows.append((moving, False, None, None, failed))
            continue
        e = p.x - x_true
        try:
            d2 = float(e @ np.linalg.solve(p.cov, e))
        except np.linalg.LinAlgError:
            d2 = float("inf")
        rows.append((moving, p.verdict == "accepted", d2, float(np.linalg.norm(e)), failed))

    def summary(sel) -> dict:
        acc = [r for r in sel if r[1]]
        d2 = np.array([r[2] for r in acc])
        err = np.array([r[3] for r in acc])
        reasons: Counter[str] = Counter(n for r in sel if not r[1] for n in r[4])
        return {
            "tips": len(sel),
            "accepted": len(acc),
            "accepted_share": len(acc) / len(sel) if sel else float("nan"),
            "inside_3sigma_share": float(np.mean(d2 <= D2_3SIGMA)) if acc else float("nan"),
            "mean_d2": float(np.mean(d2)) if acc else float("nan"),
            "median_error_mm": 1000 * float(np.median(err)) if acc else float("nan"),
            "rejected_by": dict(reasons.most_common(6)),
        }

    return {"all": summary(rows), "moving": summary([r for r in rows if r[0]]),
            "still": summary([r for r in rows if not r[0]])}


def run(scenario: str, seconds: float, mode: str, seed: int, warmup: float, fusion_set: dict | None = None) -> dict:
    work = Path(tempfile.mkdtemp(prefix="lvmd-verdicts-"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    site = work / "site.toml"
    sim = start_lvmd("sim", "--scenario", scenario, "--site-out", str(site), "--dir", str(work / "dev"),
                     "--zenoh", ep, "--seed", str(seed))
    procs = [sim]
    try:
        t_end = time.monotonic() + 40
        while not site.exists():
            if sim.poll() is not None or time.monotonic() > t_end:
                raise SystemExit(f"the simulator did not start: {sim.stdout.read() if sim.stdout else ''}")
            time.sleep(0.1)
        used = _site(site, mode, fusion_set or {})
        doc = tomllib.loads(used.read_text())
        tip_ids = [p["tip"] for p in doc.get("probe", [])] or sorted({t for p in doc.get("body", []) for t in p})
        procs.append(start_lvmd("run", "--site", str(used)))
        bus = Bus(doc["site"]["name"], client_settings(ep))
        tips: list[FusedPoint] = []
        truth: list[tuple[int, np.ndarray, bool]] = []
        lock = threading.Lock()
        keeping = threading.Event()

        def on_point(key: str, payload: bytes) -> None:
            if keeping.is_set():
                with lock:
                    tips.append(FusedPoint.from_dict(json.loads(payload)))

        def on_truth(key: str, payload: bytes) -> None:
            d = json.loads(payload)
            with lock:
                truth.append((int(d["t_ns"]), np.array(d["x"], float), bool(d.get("moving"))))

        subs = [bus.subscribe(bus.keys.point(t), on_point) for t in tip_ids]
        subs += [bus.subscribe(bus.keys.truth(t), on_truth) for t in tip_ids]
        print(f"{scenario}, {mode} mode: warming up {warmup:.0f} s, then {seconds:.0f} s of tips {tip_ids}",
              file=sys.stderr, flush=True)
        time.sleep(warmup)
        keeping.set()
        time.sleep(seconds)
        keeping.clear()
        time.sleep(0.5)  # the truth after the last tip
        for s in subs:
            s.undeclare()
        bus.close()
        with lock:
            res = judge(tips, truth)
        res |= {"scenario": scenario, "mode": mode, "seconds": seconds, "seed": seed,
                "fusion": doc.get("fusion", {})}
        return res
    finally:
        for p in reversed(procs):
            stop_group(p)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="workshop")
    ap.add_argument("--seconds", type=float, default=45.0)
    ap.add_argument("--warmup", type=float, default=5.0, help="seconds before the tips count (default 5)")
    ap.add_argument("--mode", choices=["site", "epoch", "dynamic"], default="site",
                    help="the site's [fusion] as the simulator wrote it (default), or every target in epoch "
                         "mode, or the probes' targets tracked (dynamic)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--fusion", action="append", default=[], metavar="KEY=NUMBER",
                    help="set a [fusion] number of the site (repeatable), e.g. dynamic_accel=0.02")
    ap.add_argument("--json", metavar="FILE", help="write the figures here too")
    args = ap.parse_args()
    fusion_set = {k: float(v) for k, v in (kv.split("=", 1) for kv in args.fusion)}
    res = run(args.scenario, args.seconds, args.mode, args.seed, args.warmup, fusion_set)
    for part in ("all", "moving", "still"):
        r = res[part]
        print(f"{part:<7} {r['tips']:5d} tips, accepted {r['accepted']:5d} ({100 * r['accepted_share']:5.1f} %), "
              f"of those inside 3σ {100 * r['inside_3sigma_share']:5.1f} %, mean d² {r['mean_d2']:.2f}, "
              f"median error {r['median_error_mm']:.2f} mm; rejected by {r['rejected_by']}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
