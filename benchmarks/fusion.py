"""Cooperative GLS throughput: the batched engine against a per-epoch scipy least_squares solve of
the same epochs, measured in the same run (issue 3's goal: ≥ 50× and ≥ 20,000 epochs/s at 10
mixed sensors on one core). Run with OPENBLAS_NUM_THREADS=1 for the one-core figure.

Then the cost of choosing the minimum the data prefer (issue 16 §1): distance-only epochs solved
with the mirror-side start and the multi-start, against the same solve with both switched off, on
three kinds of network: a ceiling (MScMS-I: 8 coplanar beacons facing down), random non-planar
networks with random boresights, and near-planar ones (σ 5 cm off a plane).

    python benchmarks/fusion.py [--epochs 20000] [--baseline-epochs 500] [--candidate-epochs 20000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from scipy.optimize import least_squares

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from lvmd.fusion import candidates  # noqa: E402
from lvmd.fusion.gls import solve  # noqa: E402
from lvmd.fusion.distances import solve_distances  # noqa: E402
from lvmd.fusion.multilateration import DistanceBatch  # noqa: E402
from sims.networks import observe, random_sensors  # noqa: E402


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
    ap.add_argument("--candidate-epochs", type=int, default=20000)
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
    choice_cost(args.candidate_epochs)


def distance_networks(rng, B: int, kind: str) -> DistanceBatch:
    """B epochs of 4–8 distances (σ 0.2 mm; 8 at 3 mm on the ceiling), one network per epoch."""
    N = 8
    anchors, mask, front = np.zeros((B, N, 3)), np.zeros((B, N), bool), np.zeros((B, N, 3))
    n = np.full(B, N) if kind == "ceiling" else rng.integers(4, N + 1, B)
    mask[:] = np.arange(N)[None] < n[:, None]
    anchors[..., :2] = rng.uniform(0, 10, (B, N, 2))
    if kind == "ceiling":
        anchors[..., 2], front[:] = 3.0, [0.0, 0.0, -1.0]
        X = np.column_stack([rng.uniform(0, 10, B), rng.uniform(0, 10, B), rng.uniform(0.2, 2.5, B)])
        sig = 3e-3
    else:
        anchors[..., 2] = rng.uniform(0.3, 4.0, (B, N)) if kind == "random" else 2.0 + rng.normal(0, 0.05, (B, N))
        f = rng.normal(size=(B, N, 3))
        front[:] = f / np.linalg.norm(f, axis=-1, keepdims=True)
        X = rng.uniform([0, 0, 0], [10, 10, 3], (B, 3))
        sig = 2e-4
    d = np.linalg.norm(anchors - X[:, None], axis=-1) + rng.normal(0, sig, (B, N))
    return DistanceBatch(anchors, d, np.full((B, N), sig), mask, front)


def choice_cost(epochs: int) -> None:
    rng = np.random.default_rng(1)
    mirror, multi = candidates.mirror_candidates, candidates.multistart_candidates
    print(f"\n{'network':>12} {'epochs/s':>10} {'first start only':>17} {'cost':>6} {'changed':>8}")
    for kind in ("ceiling", "random", "near-planar"):
        b = distance_networks(rng, epochs, kind)
        solve_distances(DistanceBatch(*(getattr(b, f)[:100] for f in ("anchors", "d", "sigma", "mask", "front"))))
        t = time.perf_counter()
        full = solve_distances(b)
        t_full = time.perf_counter() - t
        candidates.mirror_candidates = candidates.multistart_candidates = lambda *a, **k: None
        try:
            t = time.perf_counter()
            first = solve_distances(b)
            t_first = time.perf_counter() - t
        finally:
            candidates.mirror_candidates, candidates.multistart_candidates = mirror, multi
        changed = np.mean(np.linalg.norm(full.x - first.x, axis=1) > 1e-6)
        print(f"{kind:>12} {epochs / t_full:10.0f} {epochs / t_first:17.0f} {t_full / t_first:6.2f}× {changed:8.1%}")


if __name__ == "__main__":
    main()
