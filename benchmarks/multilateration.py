"""Epochs per second of the batched multilateration against a per-epoch scipy least_squares loop,
measured in the same run on the same epochs (a ratio, not a timed test).

    python benchmarks/multilateration.py [--epochs 20000] [--beacons 8]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import least_squares

from lvmd.fusion.distances import solve_distances
from lvmd.fusion.multilateration import DistanceBatch


def make(epochs: int, n: int, seed: int = 0) -> tuple[DistanceBatch, np.ndarray]:
    rng = np.random.default_rng(seed)
    anchors = np.concatenate([rng.uniform(0, 6, (epochs, n, 2)), np.full((epochs, n, 1), 3.0)], axis=2)
    truth = np.concatenate([rng.uniform(1, 5, (epochs, 2)), rng.uniform(0.5, 2, (epochs, 1))], axis=1)
    d = np.linalg.norm(anchors - truth[:, None], axis=-1) + rng.normal(0, 0.003, (epochs, n))
    front = np.tile([0.0, 0.0, -1.0], (epochs, n, 1))
    return DistanceBatch(anchors, d, np.full((epochs, n), 0.003), np.ones((epochs, n), bool), front), truth


def per_epoch_scipy(b: DistanceBatch, x0: np.ndarray) -> np.ndarray:
    out = np.empty_like(x0)
    for i in range(len(x0)):
        a, d, s = b.anchors[i], b.d[i], b.sigma[i]
        res = least_squares(lambda x: (np.linalg.norm(a - x, axis=1) - d) / s, x0[i], method="lm")
        out[i] = res.x
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--epochs", type=int, default=20000)
    ap.add_argument("--beacons", type=int, default=8)
    ap.add_argument("--baseline-epochs", type=int, default=2000)
    args = ap.parse_args()
    b, truth = make(args.epochs, args.beacons)
    t = time.perf_counter()
    sol = solve_distances(b)
    t_batch = time.perf_counter() - t
    nb = min(args.baseline_epochs, args.epochs)
    sub = DistanceBatch(b.anchors[:nb], b.d[:nb], b.sigma[:nb], b.mask[:nb], b.front[:nb])
    x0 = truth[:nb] + 0.05
    t = time.perf_counter()
    ref = per_epoch_scipy(sub, x0)
    t_ref = time.perf_counter() - t
    rate_b, rate_r = args.epochs / t_batch, nb / t_ref
    print(f"{args.beacons} distances per epoch")
    print(f"batched LM   : {args.epochs:7d} epochs in {t_batch:7.3f} s = {rate_b:10.0f} epochs/s")
    print(f"scipy loop   : {nb:7d} epochs in {t_ref:7.3f} s = {rate_r:10.0f} epochs/s")
    print(f"ratio        : {rate_b / rate_r:.1f}x")
    print(f"max |x_batched - x_scipy| = {np.max(np.abs(sol.x[:nb] - ref)):.2e} m")


if __name__ == "__main__":
    main()
