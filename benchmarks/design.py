"""Network design throughput (issue 6): localisations per second of the batched path of
`lvmd design` (one `gls.solve` per repositioning) against a per-point loop over the same
observations (one `gls.solve` per point) in the same run; then the full seed 001 preset timed.

    .venv/bin/python benchmarks/design.py [--full]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lvmd.design import seed001  # noqa: E402
from lvmd.design.run import run_study  # noqa: E402
from lvmd.fusion import gls  # noqa: E402


def capture_batches(study, s, p_a, reps):
    """The ObsBatches `simulate` solves (one per repositioning), captured from its own code."""
    batches = []
    real = gls.solve

    def keep(b, *a, **k):
        batches.append(b)
        return real(b, *a, **k)
    seed001.gls.solve = keep
    try:
        study.reps = reps
        seed001.simulate(study, 1, s, p_a, np.random.default_rng(5))
    finally:
        seed001.gls.solve = real
    return batches


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="also time the full preset (140 × 200 × 100)")
    args = ap.parse_args()
    study = seed001.seed001_preset()
    for s, p in ((1.0, 0.175), (1.5, 0.175)):
        batches = capture_batches(study, s, p, 5)
        n = sum(b.B for b in batches)
        t = time.perf_counter()
        for b in batches:
            gls.solve(b)
        t_batch = time.perf_counter() - t
        t = time.perf_counter()
        for b in batches:
            for i in range(b.B):
                gls.solve(b.take(np.array([i])))
        t_loop = time.perf_counter() - t
        print(f"s = {s} m, pA = {100 * p:.1f} %: {n} points, ≤ {batches[0].a_mask.shape[1]} cameras each; "
              f"batched {n / t_batch:,.0f} localisations/s, per-point loop {n / t_loop:,.0f}/s: "
              f"ratio {t_loop / t_batch:.1f}×")
    if args.full:
        study = seed001.seed001_preset()
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            run_study(study, d, progress=open("/dev/null", "w"))
            el = time.perf_counter() - t
        n = 140 * study.reps * study.points
        print(f"full seed 001 preset: {n:,} localisations in {el:.0f} s ({n / el:,.0f}/s, both cores)")


if __name__ == "__main__":
    main()
