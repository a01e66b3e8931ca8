"""`lvmd design`: run a study's configurations (in parallel), resumable, with progress; write
DIR/results.csv and DIR/results.json in seed 001 Table A.1's units (mm, €/m², %).

Each finished configuration is written at once to DIR/configs/<no>.json; a run started again on
the same DIR (same study) skips those, so an interrupted run resumes. Each configuration draws
from its own generator, seeded by (study seed, configuration no.), so a result does not depend on
the order, the number of workers or on resuming.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import IO, Any

import numpy as np

from lvmd.design.seed001 import DeviceType, Result, Study, grid, seed001_preset, simulate
from lvmd.progress import WorkEstimate

log = logging.getLogger("lvmd.design")

CSV_COLUMNS = ("config", "delta", "s", "pA", "cost", "Cvg", "mu_d", "sigma_d", "mu_P", "sigma_P")


def load_spec(path: str) -> Study:
    """A study from TOML: `[study]` (area_m, height_m, mount_height_m, spacings_m, p_a for two
    types or shares for any number, reps, points, min_devices, seed, weighting) and `[[type]]`
    tables (name, kind, sigma_angle_deg, sigma_distance_m, sigma_location_m, sigma_orientation_deg,
    phi_min_deg, phi_max_deg, d_max_m, cost); with p_a the first type is type A."""
    doc = tomllib.loads(Path(path).read_text())
    st = doc.get("study", {})
    types = doc.get("type", [])
    if not types:
        raise ValueError(f"{path}: no [[type]] tables")
    if len(types) < 2 and "shares" not in st:
        raise ValueError(f"{path}: one [[type]] needs [study] shares = [[1.0]]")
    try:
        tt = tuple(DeviceType(**t) for t in types)
        args: dict[str, Any] = {
            k: tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
            for k, v in st.items()
        }
        study = Study(types=tt, **args)
    except TypeError as e:
        raise ValueError(f"{path}: {e}") from None
    for t in tt:
        if t.kind not in ("angles", "distance", "hybrid"):
            raise ValueError(f"{path}: type {t.name!r}: kind must be angles, distance or hybrid, got {t.kind!r}")
        if t.kind != "angles" and t.sigma_distance_m <= 0:
            raise ValueError(f"{path}: type {t.name!r}: a {t.kind} device needs sigma_distance_m > 0")
    if not study.spacings_m or not (study.p_a or study.shares):
        raise ValueError(f"{path}: [study] needs spacings_m and p_a (two types) or shares")
    for m in study.shares:
        study.shares_of(m)
    return study


def study_key(study: Study) -> dict:
    """The study as JSON sees it (tuples become lists), to tell a resumable DIR from another study's."""
    return json.loads(json.dumps(asdict(study)))


def _one(study: Study, config: int, s: float, p_a: float | tuple[float, ...]) -> tuple[dict, float]:
    """One configuration's result and the seconds its worker spent on it."""
    t0 = time.perf_counter()
    rng = np.random.default_rng([study.seed, config])
    if study.mode == "analytic":
        from lvmd.design.analytic import predict

        return predict(study, config, s, p_a, rng).to_dict(), time.perf_counter() - t0
    return simulate(study, config, s, p_a, rng).to_dict(), time.perf_counter() - t0


def _seconds(s: float) -> str:
    return f"{s:.1f}" if s < 10 else f"{s:.0f}"


def work_size(study: Study, s: float) -> float:
    """What a configuration costs, up to a constant: repositionings × points × devices (every
    repositioning places every device and tests every point against it)."""
    return float(study.reps * study.points * len(grid(study, s)))


def run_study(
    study: Study, out_dir: str, only: set[int] | None = None, workers: int | None = None, progress: IO[str] = sys.stderr
) -> list[Result]:
    out = Path(out_dir)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    key_file = out / "study.json"
    key = study_key(study)
    if key_file.exists() and json.loads(key_file.read_text()) != key:
        raise ValueError(f"{out_dir} holds results of a different study; use another --out or delete it")
    key_file.write_text(json.dumps(key, indent=1))
    todo = [c for c in study.configurations() if only is None or c[0] in only]
    done: dict[int, dict] = {}
    for c in todo:
        f = out / "configs" / f"{c[0]}.json"
        if f.exists():
            done[c[0]] = json.loads(f.read_text())
    pending = [c for c in todo if c[0] not in done]
    if done:
        print(
            f"lvmd design: resuming, {len(done)} of {len(todo)} configuration(s) already in {out_dir}",
            file=progress,
            flush=True,
        )
    t0 = time.monotonic()
    workers = workers or min(len(pending), os.cpu_count() or 1) or 1
    estimate = WorkEstimate({k: work_size(study, s) for k, s, _ in pending}, workers)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(_one, study, k, s, p): k for k, s, p in pending}
        for fut in as_completed(futs):
            r, took_s = fut.result()
            (out / "configs" / f"{r['config']}.json").write_text(json.dumps(r))
            done[r["config"]] = r
            el = time.monotonic() - t0
            estimate.done(r["config"], took_s, el)
            print(
                f"lvmd design: {len(done)}/{len(todo)} configurations; config {r['config']} "
                f"(s {r['s']} m, pA {100 * r['pA']:.1f} %): sigma_d {r['sigma_d']:.2f} mm, Cvg {r['Cvg']:.1f} %; "
                f"{el:.0f} s elapsed, ≈ {_seconds(estimate.seconds_left(el))} s left",
                file=progress,
                flush=True,
            )
    results = [Result(**done[k]) for k, _, _ in todo]
    write_results(out, results)
    return results


def write_results(out: Path, results: list[Result]) -> None:
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for r in results:
            w.writerow(
                [
                    r.config,
                    f"{r.delta:.2f}",
                    f"{r.s:.2f}",
                    f"{100 * r.pA:.1f}",
                    f"{r.cost:.1f}",
                    f"{r.Cvg:.1f}",
                    f"{r.mu_d:.2f}",
                    f"{r.sigma_d:.2f}",
                    f"{r.mu_P:.2f}",
                    f"{r.sigma_P:.2f}",
                ]
            )
    (out / "results.json").write_text(
        json.dumps(
            {
                "units": {
                    "delta": "devices/m²",
                    "s": "m",
                    "pA": "fraction",
                    "cost": "€/m²",
                    "Cvg": "%",
                    "Cvg3": "%",
                    "mu_d": "mm",
                    "sigma_d": "mm",
                    "mu_P": "mm",
                    "sigma_P": "mm",
                },
                "results": [r.to_dict() for r in results],
            },
            indent=1,
        )
    )


def preset(name: str) -> Study:
    if name == "seed001":
        return seed001_preset()
    raise ValueError(f"unknown preset {name!r}; known: seed001")


def parse_requirements(text: str) -> list[tuple[str, str, float]]:
    """ "sigma_d<=5,Cvg>=95" → [("sigma_d", "<=", 5.0), ("Cvg", ">=", 95.0)] (names of results.csv)."""
    out = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        for op in ("<=", ">=", "<", ">"):
            if op in part:
                name, _, value = part.partition(op)
                name = name.strip()
                if name not in CSV_COLUMNS:
                    raise ValueError(
                        f"requirement {part!r}: unknown quantity {name!r}; one of {', '.join(CSV_COLUMNS)}"
                    )
                try:
                    out.append((name, op, float(value)))
                except ValueError:
                    raise ValueError(f"requirement {part!r}: {value!r} is not a number") from None
                break
        else:
            raise ValueError(f"requirement {part!r}: expected NAME<=VALUE or NAME>=VALUE")
    return out


def _value(r: Result, name: str) -> float:
    v = getattr(r, name)
    return 100.0 * v if name == "pA" else v  # as in results.csv


def select(results: list[Result], requirements: list[tuple[str, str, float]]) -> Result | None:
    """The cheapest configuration meeting every requirement (seed 001 §3.2.3, §3.3); ties go to
    the smaller σ_d."""
    ops = {"<=": lambda a, b: a <= b, ">=": lambda a, b: a >= b, "<": lambda a, b: a < b, ">": lambda a, b: a > b}
    ok = [r for r in results if all(ops[op](_value(r, n), v) for n, op, v in requirements)]
    return min(ok, key=lambda r: (round(r.cost, 6), r.sigma_d)) if ok else None
