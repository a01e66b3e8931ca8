"""Cooperative GLS throughput: the batched engine against a per-epoch scipy least_squares solve of
the same epochs, measured in the same run (issue 3's goal: ≥ 50× and ≥ 20,000 epochs/s at 10
mixed sensors on one core). Run with OPENBLAS_NUM_THREADS=1 for the one-core figure.

    python benchmarks/fusion.py [--epochs 20000] [--baseline-epochs 500]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from lvmd.fusion.gls import solve  # noqa: E402
from tests.netsim import observe, random_sensors  # noqa: E402


def mixed(rng, n: int):
    """n sensors: ~20 % hybrid (trackers), 40 % angular (cameras), 40 % distance."""
    nh = max(1, n // 5)
    na = max(1, (n - nh) // 2)
    nd = n - nh - na
    out = [random_sensors(rng, nh, "hybrid"), random_sensors(rng, na, "angles")]
    if nd:
        out.append(random_sensors(rng, nd, "distance", height=(4.0, 6.0)))
    return out


def scipy_epoch(b, i, x0):
    """The same model as direct residuals, one epoch at a time."""
    def res(x):
        r = []
        m = b.d_mask[i]
        if m.any():
            r.append((b.d_val[i, m] - np.linalg.norm(x - b.d_pos[i, m], axis=1)) / np.sqrt(b.d_var[i, m]))
        for pre in ("a", "h"):
            m = getattr(b, f"{pre}_mask")[i]
            if not m.any():
                continue
            pos, R, val = getattr(b, f"{pre}_pos")[i, m], getattr(b, f"{pre}_R")[i, m], getattr(b, f"{pre}_val")[i, m]
            loc = np.einsum("nji,nj->ni", R, x - pos)
            rho = np.linalg.norm(loc, axis=1)
            th, ph = (val[:, 0], val[:, 1]) if pre == "a" else (val[:, 1], val[:, 2])
            dth = np.angle(np.exp(1j * (th - np.arctan2(loc[:, 1], loc[:, 0]))))
            r.append(dth / 5e-5)
            r.append((ph - np.arcsin(loc[:, 2] / rho)) / 5e-5)
            if pre == "h":
                r.append((val[:, 0] - rho) / 5e-4)
        return np.concatenate(r)
    return least_squares(res, x0, method="lm").x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--epochs", type=int, default=20000)
    ap.add_argument("--baseline-epochs", type=int, default=500)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'sensors':>7} {'batched ep/s':>13} {'scipy ep/s':>11} {'ratio':>7} {'max |dx| m':>11}")
    for n in (3, 10, 30, 100):
        sensors = mixed(rng, n)
        X = np.column_stack([rng.uniform(5, 15, args.epochs), rng.uniform(5, 15, args.epochs),
                             rng.uniform(0.5, 3.0, args.epochs)])
        b = observe(rng, sensors, X, (5e-4, 0.0), 5e-5)
        solve(b.take(np.arange(100)))  # warm-up
        t = time.perf_counter()
        sol = solve(b)
        t_b = time.perf_counter() - t
        nb = min(args.baseline_epochs, args.epochs)
        t = time.perf_counter()
        ref = np.array([scipy_epoch(b, i, X[i] + 0.01) for i in range(nb)])
        t_r = time.perf_counter() - t
        rb, rr = args.epochs / t_b, nb / t_r
        print(f"{n:7d} {rb:13.0f} {rr:11.0f} {rb / rr:7.1f} {np.max(np.abs(sol.x[:nb] - ref)):11.1e}")


if __name__ == "__main__":
    main()
