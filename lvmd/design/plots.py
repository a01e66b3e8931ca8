"""Seed 001 Figs. 7–8 for a study's results: σ_d and cost per m² as contour maps over density δ and
type-A share p_A, with the coverage regions Cvg < 95 %, 95–99 %, ≥ 99 % (PNG and SVG in DIR)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lvmd.design.seed001 import Result


def grids(results: list[Result]):
    """(δ levels, p_A levels in %, {quantity: 2-D array [p_A, δ]}) of a full study."""
    deltas = sorted({round(r.delta, 9) for r in results})
    pas = sorted({round(100 * r.pA, 9) for r in results})
    if len(deltas) < 2 or len(pas) < 2:
        raise ValueError("plots need at least two density and two mix levels (run without --only)")
    idx = {(round(r.delta, 9), round(100 * r.pA, 9)): r for r in results}
    out = {}
    for q in ("sigma_d", "cost", "Cvg"):
        a = np.full((len(pas), len(deltas)), np.nan)
        for i, p in enumerate(pas):
            for j, d in enumerate(deltas):
                if (d, p) in idx:
                    a[i, j] = getattr(idx[(d, p)], q)
        out[q] = a
    return np.array(deltas), np.array(pas), out


def plot(results: list[Result], out_dir: str, selected: Result | None = None) -> list[str]:
    """Write sigma_d.{png,svg} and cost.{png,svg}; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    D, P, g = grids(results)
    written = []
    for q, label, cmap in (("sigma_d", "σ_d [mm]", "viridis"), ("cost", "c [€/m²]", "magma")):
        fig, ax = plt.subplots(figsize=(7, 5))
        cs = ax.contourf(D, P, g[q], levels=14, cmap=cmap)
        ax.contour(D, P, g[q], levels=cs.levels, colors="k", linewidths=0.3)
        fig.colorbar(cs, ax=ax, label=label)
        cvg = g["Cvg"]
        ax.contourf(D, P, cvg, levels=[-1, 95, 99, 101], colors="none", hatches=["xx", "..", None])
        c2 = ax.contour(D, P, cvg, levels=[95, 99], colors=["red", "orange"], linewidths=1.5)
        ax.clabel(c2, fmt={95: "Cvg 95 %", 99: "Cvg 99 %"}, fontsize=8)
        if selected is not None:
            ax.plot(
                [selected.delta],
                [100 * selected.pA],
                "w*",
                markersize=14,
                markeredgecolor="k",
                label=f"selected: no. {selected.config}",
            )
            ax.legend(loc="upper right")
        ax.set_xlabel("δ [devices/m²]")
        ax.set_ylabel("p_A [%]")
        ax.set_title(f"{label.split(' ')[0]} over density and mix (hatched: Cvg < 95 % ×, 95–99 % ·)")
        for ext in ("png", "svg"):
            path = str(Path(out_dir) / f"{q}.{ext}")
            fig.savefig(path, dpi=120)
            written.append(path)
        plt.close(fig)
    return written
