"""Seed 000 §5.1 (Table 1) and §5.2 (Table 2) by simulation with the batched engine; prints
markdown for docs/validation.md. Parameters as in the paper, with our reading of its units
(see docs/validation.md):

    python scripts/seed000_tables.py [--layouts 30] [--points 1000]
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from lvmd.fusion.gls import competitive, solve  # noqa: E402
from sims.networks import observe, random_sensors  # noqa: E402

SIG_D = (0.0, 2.5e-6)            # eq. 37/39: 2.5·d·10⁻³ read as mm per m
SIG_LT = np.radians(8e-4)        # eq. 37: degrees
SIG_CAM = np.radians(3e-3)       # eq. 40: degrees


def both(b, systems):
    """Cooperative solution, competitive positions and the number of systems used."""
    x, _, _, used, _ = competitive(b, systems)
    return solve(b), x, used


def stats_mm(e):
    e = np.asarray(e) * 1000
    return e.mean(), np.percentile(e, 25), np.percentile(e, 75)


def table1(rng, layouts, points):
    print("| LTs | coop mean | Q1 | Q3 | comp mean | Q1 | Q3 |")
    print("|---|---|---|---|---|---|---|")
    for n in range(2, 11):
        ec, ep = [], []
        for _ in range(layouts):
            lts = random_sensors(rng, n, "hybrid", room=20.0, height=(1.0, 2.0))
            X = np.column_stack([rng.uniform(0, 20, points), rng.uniform(0, 20, points), rng.uniform(0, 3, points)])
            b = observe(rng, [lts], X, SIG_D, SIG_LT)
            coop, comp, used = both(b, [{"h": [k]} for k in range(n)])
            ec.append(np.linalg.norm(coop.x - X, axis=1))
            ep.append(np.linalg.norm(comp - X, axis=1))
        c, p = stats_mm(np.concatenate(ec)), stats_mm(np.concatenate(ep))
        print(f"| {n} | {c[0]:.4f} | {c[1]:.4f} | {c[2]:.4f} | {p[0]:.4f} | {p[1]:.4f} | {p[2]:.4f} |")


def table2(rng, layouts, points):
    ns = range(4, 11)
    print("| angular \\ distance | " + " | ".join(f"{d}" for d in ns) + " |")
    print("|---|" + "---|" * len(ns))
    for na in ns:
        row = []
        for nd in ns:
            ec, ep = [], []
            for _ in range(layouts):
                cams = random_sensors(rng, na, "angles", room=20.0, height=(2.0, 3.0))
                dist = random_sensors(rng, nd, "distance", room=20.0, height=(1.0, 2.0))
                X = np.column_stack([rng.uniform(0, 20, points), rng.uniform(0, 20, points), rng.uniform(0, 1, points)])
                b = observe(rng, [cams, dist], X, SIG_D, SIG_CAM)
                coop, comp, used = both(b, [{"a": list(range(na))}, {"d": list(range(nd))}])
                good = coop.ok & (used == 2)
                ec.append(np.linalg.norm(coop.x - X, axis=1)[good])
                ep.append(np.linalg.norm(comp - X, axis=1)[good])
            ec, ep = np.concatenate(ec), np.concatenate(ep)
            gross = ep > 1e-3   # competitive multilateration alone on its mirror side (> 1 mm)
            row.append(f"{stats_mm(ec)[0]:.4f} / {stats_mm(ep[~gross])[0]:.4f} ({100 * gross.mean():.1f} %)")
        print(f"| {na} | " + " | ".join(row) + " |")


def table_53(rng, reps=30):
    """§5.3 set-up in simulation: an LT and a 3-camera bar (PS) 3 m from a 1.456 m scale bar with
    points A, B, C; each point measured `reps` times; mean and σ of the three distances."""
    from lvmd.geometry import rotation
    A = np.array([2.0, 3.0, 1.0])
    u = np.array([1.0, 0.2, 0.0]) / np.linalg.norm([1.0, 0.2, 0.0])
    pts = np.array([A, A + 0.728294 * u, A + 1.455996 * u])
    lt = {"kind": "hybrid", "pos": np.array([[2.5, -1.0, 1.5]]), "R": rotation(0, 0, 1.2)[None]}
    # PS: three cameras on a 1 m bar looking along +y (local z = optical axis)
    R_ps = rotation(np.radians(-90), 0.0, 0.0)
    cams = {"kind": "angles", "pos": np.array([[2.0, 0.0, 1.8], [2.5, 0.0, 1.8], [3.0, 0.0, 1.8]]),
            "R": np.stack([R_ps] * 3)}
    X = np.repeat(pts, reps, axis=0)
    b = observe(rng, [lt, cams], X, SIG_D, SIG_CAM)
    # LT is hybrid row 0; cameras are angular rows 0, 1, 2 (central camera = 1)
    configs = {
        "LT": solve(b.restricted(h=[0])).x,
        "PS": solve(b.restricted(a=[0, 1, 2])).x,
        "Competitive LT + PS": both(b, [{"h": [0]}, {"a": [0, 1, 2]}])[1],
        "Cooperative LT + PS": solve(b).x,
        "Cooperative LT + 2C": solve(b.restricted(h=[0], a=[0, 2])).x,
        "Cooperative LT + 1C": solve(b.restricted(h=[0], a=[1])).x,
    }
    print("| config | d_AB | σ | d_BC | σ | d_AC | σ |")
    print("|---|---|---|---|---|---|---|")
    nominal = [np.linalg.norm(pts[0] - pts[1]), np.linalg.norm(pts[1] - pts[2]), np.linalg.norm(pts[0] - pts[2])]
    print("| nominal | " + " | ".join(f"{1000 * d:.3f} | -" for d in nominal) + " |")
    for name, x in configs.items():
        x = x.reshape(3, reps, 3)
        cells = []
        for i, j in ((0, 1), (1, 2), (0, 2)):
            d = np.linalg.norm(x[i] - x[j], axis=1) * 1000
            cells.append(f"{d.mean():.3f} | {d.std(ddof=1):.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--layouts", type=int, default=30)
    ap.add_argument("--points", type=int, default=1000)
    args = ap.parse_args()
    rng = np.random.default_rng(2016)
    print("Table 1 (mm)\n")
    table1(rng, args.layouts, args.points)
    print("\nTable 2, mean error (mm): cooperative / competitive without gross failures (share of "
          "points where competitive failed by > 1 mm)\n")
    table2(rng, max(1, args.layouts // 3), args.points)
    print("\n§5.3 scale bar (mm), simulated\n")
    table_53(rng)


if __name__ == "__main__":
    main()
