"""The fusion loop's columnar path against its row path, in one process (issue 13 item 2).

A recorded session (default: the golden workshop recording, replayed through its drivers) is cut
into lvm.obsbatch/1 batches per sensor of up to 4 rows, arriving 0–40 ms late, every target in
dynamic mode with a point per update (as `benchmarks/pipeline.py` runs workshop-full). The same
batches go through `FusionLoop.ingest` with `columnar=False` (an `Observation` per row, the
reference) and `columnar=True` in lock step, batch by batch, and the script prints µs per
observation of each and their ratio per round, and checks that both published the same points,
byte for byte.

    .venv/bin/python benchmarks/columnar.py [--rounds 5] [--recording DIR] [--point-wire batch]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lvmd import obsbatch  # noqa: E402
from lvmd.bus import Keys  # noqa: E402
from lvmd.fusion_loop import FusionLoop  # noqa: E402
from lvmd.record import replayed_observations  # noqa: E402
from lvmd.site import POINT_WIRES, parse_site  # noqa: E402


class _Bus:
    """What the loop publishes, kept (the points are compared), nothing sent."""

    def __init__(self, keys) -> None:
        self.keys, self.out = keys, []

    def put(self, key, payload, attachment=None) -> None:
        self.out.append((key, payload))

    def diag(self, *a, **k) -> None:
        pass

    def put_json(self, key, obj) -> None:
        pass


def stream(directory: Path, point_wire: str, copies: int = 1, seed: int = 13):
    """The site (every target dynamic, a point per update) and the batches in arrival order; the
    session `copies` times, each later than the last (times and sequence numbers moved on)."""
    _, one = replayed_observations(str(directory))
    t0, t1 = min(o.t_ns for o in one), max(o.t_ns for o in one)
    seqs = max(o.seq for o in one) + 1
    obs = [
        dataclasses.replace(o, t_ns=o.t_ns + c * (t1 - t0 + 10**8), seq=o.seq + c * seqs)
        for c in range(copies)
        for o in one
    ]
    doc = tomllib.loads((directory / "site.toml").read_text())
    doc.setdefault("fusion", {}).update(mode="dynamic", dynamic_rate_hz=0.0)
    doc.setdefault("zenoh", {})["point_wire"] = point_wire
    site = parse_site(doc, str(directory / "site.toml"))
    runs: list[list] = [[]]
    for o in sorted(obs, key=lambda o: o.t_ns):
        if runs[-1] and (runs[-1][-1].sensor != o.sensor or len(runs[-1]) == 4):
            runs.append([])
        runs[-1].append(o)
    rng = np.random.default_rng(seed)
    arrivals = sorted((r[-1].t_ns + int(rng.uniform(0, 0.04) * 1e9), k) for k, r in enumerate(runs))
    key = f"lvm/@v1/{site.name}/obsbatch/"
    return site, [(t, key + runs[k][0].sensor, obsbatch.encode(runs[k])) for t, k in arrivals]


def run(site, samples, keys: Keys) -> tuple[dict[bool, float], dict[bool, list], int]:
    """Both paths over the same batches in lock step, batch by batch (this machine's speed moves by
    ±30 % within seconds; paired calls see the same machine): µs per fused observation of each
    path, what each published, observations fused."""
    clock = [samples[0][0]]
    loops, spent = {}, {False: 0, True: 0}
    for columnar in (False, True):
        loops[columnar] = FusionLoop(site, _Bus(keys), now_ns=lambda: clock[0], warm_up=False, columnar=columnar)
    order = [(False, True), (True, False)]
    for k, (t_ns, key, payload) in enumerate(samples):
        clock[0] = t_ns
        for columnar in order[k % 2]:  # which goes first alternates too
            loop = loops[columnar]
            t = time.perf_counter_ns()
            loop._publish(loop.ingest(key, payload))
            loop._flush_points()
            spent[columnar] += time.perf_counter_ns() - t
    n = loops[True].counters["observations"]
    assert n == loops[False].counters["observations"]
    return {c: spent[c] / 1e3 / max(n, 1) for c in spent}, {c: loops[c].bus.out for c in loops}, n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="runs of both paths (default 5)")
    ap.add_argument(
        "--recording",
        type=Path,
        default=ROOT / "tests" / "data" / "golden" / "workshop",
        help="a recorded session directory (lvmd record); default the golden workshop",
    )
    ap.add_argument("--point-wire", choices=POINT_WIRES, default="batch", help="how points go out (default batch)")
    ap.add_argument(
        "--copies", type=int, default=5, help="the session this many times, one after the other (default 5)"
    )
    args = ap.parse_args()
    logging.getLogger("lvmd").setLevel(logging.ERROR)  # the recording's own sequence gaps, said per run
    site, samples = stream(args.recording, args.point_wire, args.copies)
    keys = Keys(site.name)
    run(site, samples[: len(samples) // 5], keys)  # compile and warm both paths first
    rows, cols = [], []
    for _ in range(args.rounds):
        us, outs, n = run(site, samples, keys)
        rows.append(us[False])
        cols.append(us[True])
    same = outs[True] == outs[False]
    ratios = [r / c for r, c in zip(rows, cols, strict=True)]
    print(f"{len(samples)} batches, {n} observations fused, {len(outs[True])} point samples; same output: {same}")
    print(f"row path (an Observation per row): {' '.join(f'{x:.1f}' for x in rows)} µs/obs")
    print(f"columnar path:                     {' '.join(f'{x:.1f}' for x in cols)} µs/obs")
    print(f"row / columnar per round: {' '.join(f'{x:.2f}' for x in ratios)}; median {np.median(ratios):.2f}×")
    if not same:
        sys.exit("the two paths published different points")


if __name__ == "__main__":
    main()
