"""The book's robot protocol (A5) in simulation: error of the fused receiver position against the
speed of a robot moving it along a 1 m straight line, epoch mode (each revolution's four
transmitters fused as if simultaneous) against dynamic mode (the EKF, each observation at its own
time). Prints the table of docs/validation.md.

    .venv/bin/python scripts/robot_protocol.py [--seconds 20] [--seed 1]
"""

from __future__ import annotations

import argparse
import io
import json

import numpy as np

from lvmd.fusion.offline import fuse_stream
from lvmd.site import parse_site
from sims import robot

SPEEDS_MM_S = (10, 30, 100, 300, 1000)


def errors(mode: str, speed_m_s: float, seconds: float, seed: int, accepted_only: bool = True) -> np.ndarray:
    """|x − x_true(t_ns)| of every (accepted) point of the receiver, m."""
    rng = np.random.default_rng(seed)
    txs = robot.network(rng)
    X, _ = robot.line_motion(speed_m_s)
    obs = robot.observe(txs, X, seconds, rng)
    site = parse_site(robot.site_document(txs, mode))
    out = io.StringIO()
    fuse_stream(site, io.StringIO("".join(o.to_json() + "\n" for o in obs)), out)
    pts = [json.loads(line) for line in out.getvalue().splitlines()]
    pts = [p for p in pts if p["x"] is not None and (p["verdict"] == "accepted" or not accepted_only)
           and (mode == "epoch" or p["method"] == "tracked")]
    x = np.array([p["x"] for p in pts])
    t = np.array([p["t_ns"] for p in pts])
    return np.linalg.norm(x - robot.truth_at(X, t), axis=1)


def table(seconds: float, seed: int) -> list[dict]:
    rows = []
    for v in SPEEDS_MM_S:
        row = {"speed_mm_s": v}
        for mode in ("epoch", "dynamic"):
            e = errors(mode, v / 1000.0, seconds, seed) * 1000.0
            row[mode] = {"rms_mm": float(np.sqrt(np.mean(e**2))), "p95_mm": float(np.percentile(e, 95)),
                         "points": int(len(e))}
        e_all = errors("epoch", v / 1000.0, seconds, seed, accepted_only=False) * 1000.0
        row["epoch_all"] = {"rms_mm": float(np.sqrt(np.mean(e_all**2))), "points": int(len(e_all))}
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rows = table(args.seconds, args.seed)
    print("| speed (mm/s) | epoch RMS, accepted (mm) | epoch p95 (mm) | epoch RMS, all (mm) | epochs accepted / all "
          "| dynamic RMS (mm) | dynamic p95 (mm) | tracked points |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        e, a, d = r["epoch"], r["epoch_all"], r["dynamic"]
        print(f"| {r['speed_mm_s']} | {e['rms_mm']:.3f} | {e['p95_mm']:.3f} | {a['rms_mm']:.3f} | {e['points']} / {a['points']} "
              f"| {d['rms_mm']:.3f} | {d['p95_mm']:.3f} | {d['points']} |")


if __name__ == "__main__":
    main()
