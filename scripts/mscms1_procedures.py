"""Book §5.5.4's comparison, as the book ran it: for each of the four topologies (8, 16, 20, 24
beacons at random over the 30 m² ceiling) and 5 replications, one simulated session (through the
Cricket driver's byte handling: tests/support/mscms1_sessions.py) fed to the three MScMS-I
procedures and to seed 003's `network` method (datum free, every beacon estimated), each layout
judged by ε (eq. 5.15) after a robust rigid fit to the truth. Prints the table of mean ε (mm) and
the run time. Usage: python scripts/mscms1_procedures.py [--replications 5] [--rough]"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lvmd.calibration.evaluation import epsilon  # noqa: E402
from lvmd.calibration.mscms1 import Mscms1  # noqa: E402
from lvmd.calibration.network import Network  # noqa: E402
from lvmd.calibration.stations import CalibrationError  # noqa: E402
from sims.mscms1_book import TOPOLOGIES  # noqa: E402
from tests.support.mscms1_sessions import session  # noqa: E402

METHODS = ("mscms1-anchored", "mscms1-planar", "mscms1-free", "network")


def layout_of(s, method):
    if method == "network":
        plan = replace(s.plan, method="network", datum="free", stations=[replace(st, pose=None) for st in s.plan.stations])
        net = Network(s.site, plan, s.observations)
        sol = net.solve()
        return {sid: sol.x[c : c + 3] for sid, c in net.layout.sensor_col.items()}, sol.converged
    res = Mscms1(s.site, replace(s.plan, method=method, datum="fixed" if method == "mscms1-anchored" else "free"),
                 s.observations).solve()
    return res.positions, res.converged


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--replications", type=int, default=5)
    ap.add_argument("--rough", action="store_true", help="placements not level (breaks procedure 3)")
    args = ap.parse_args()
    print(f"{'N':>3} " + " ".join(f"{m:>16}" for m in METHODS) + "   (mean ε, mm; [min–max]; * = some not converged, ! = some failed to start)")
    t0 = time.perf_counter()
    for n in TOPOLOGIES:
        eps = {m: [] for m in METHODS}
        flags = {m: "" for m in METHODS}
        for rep in range(args.replications):
            s = session(n, seed=100 * n + rep, planar=not args.rough)
            for m in METHODS:
                try:
                    pos, ok = layout_of(s, m)
                except CalibrationError as e:  # reported, not hidden: the method could not start
                    print(f"  N = {n}, replication {rep}: {m}: {e}", file=sys.stderr)
                    eps[m].append(np.nan)
                    flags[m] = "!"
                    continue
                ids = sorted(pos)
                eps[m].append(epsilon(np.array([pos[i] for i in ids]), np.array([s.truth[i] for i in ids])))
                flags[m] = flags[m] or ("" if ok else "*")
        row = " ".join(f"{1000 * np.nanmean(v):7.1f} [{1000 * np.nanmin(v):4.1f}–{1000 * np.nanmax(v):5.1f}]{flags[m]:1}"
                       if not np.all(np.isnan(v)) else f"{'failed':>16}"
                       for m, v in eps.items())
        print(f"{n:>3} {row}", flush=True)
    print(f"{time.perf_counter() - t0:.0f} s for {len(TOPOLOGIES) * args.replications} sessions")


if __name__ == "__main__":
    main()
