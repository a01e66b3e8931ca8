"""`lvmd design`: network design, seed 001's Monte Carlo of density × mix × cost."""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path

from lvmd.cli.args import Subparsers, in_file, out_dir, positive_int
from lvmd.errors import UsageError
from lvmd.tables import dump_site_toml


def add_parser(sub: Subparsers) -> None:
    de = sub.add_parser(
        "design",
        help="network design: seed 001's Monte Carlo of density × mix × cost",
        description="Simulate triangulation networks at every (density, mix) configuration "
        "(seed 001 §3.1) with the fusion's batched GLS and write DIR/results.csv "
        "and DIR/results.json (mm, €/m², %). Resumable: finished configurations "
        "are kept in DIR/configs/.",
    )
    de.add_argument("--spec", help="study file (TOML: [study], two [[type]] tables)")
    de.add_argument("--preset", help="a built-in study: seed001 (the paper's application, Table 1)")
    de.add_argument("--out", required=True, help="output directory (created; reused to resume)")
    de.add_argument("--only", help="configuration numbers, e.g. 1,13,33")
    de.add_argument("--reps", type=positive_int, help="repositionings R per configuration")
    de.add_argument("--points", type=positive_int, help="points M per repositioning")
    de.add_argument("--min-devices", type=int, choices=[2, 3], help="coverage rule: N ≥ 2 (paper) or N ≥ 3")
    de.add_argument("--seed", type=int)
    de.add_argument(
        "--weighting",
        choices=["angles", "pose"],
        help="GLS weights: angles (the paper's eq. 18) or pose (also the devices' calibration σ)",
    )
    de.add_argument("--workers", type=positive_int, help="processes (default: one per core)")
    de.add_argument(
        "--analytic",
        action="store_true",
        help="predict σ_d by the law of propagation of uncertainty instead of sampling the noise "
        "(layouts and points are still drawn; fewer --reps suffice)",
    )
    de.add_argument("--no-plots", action="store_true", help="do not draw the σ_d and cost maps")
    de.add_argument(
        "--site-out",
        help="write the selected configuration's layout as a site file "
        "(`lvmd sim --scenario design --site-in FILE` simulates it)",
    )
    de.add_argument("--require", help='select the cheapest configuration meeting these, e.g. "sigma_d<=5,Cvg>=95"')
    de.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lvmd.design.run import load_spec, parse_requirements, preset, run_study, select

    if bool(args.spec) == bool(args.preset):
        print("lvmd design: give exactly one of --spec FILE or --preset NAME", file=sys.stderr)
        return 2
    if args.spec:
        in_file(args.spec, "--spec")
    out_dir(args.out, "--out")
    try:
        study = load_spec(args.spec) if args.spec else preset(args.preset)
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"--spec {args.spec}: not valid TOML: {e}") from None
    except (OSError, ValueError) as e:
        print(f"lvmd design: {e}", file=sys.stderr)
        return 2
    if args.analytic:
        study.mode = "analytic"
    for name in ("reps", "points", "min_devices", "seed", "weighting"):
        if getattr(args, name) is not None:
            setattr(study, name, getattr(args, name))
    only = None
    if args.only:
        try:
            only = {int(x) for x in args.only.split(",") if x.strip()}
        except ValueError:
            print(f"lvmd design: --only {args.only!r}: expected configuration numbers, e.g. 1,13,33", file=sys.stderr)
            return 2
    try:
        reqs = parse_requirements(args.require) if args.require else []
        results = run_study(study, args.out, only=only, workers=args.workers)
    except ValueError as e:
        print(f"lvmd design: {e}", file=sys.stderr)
        return 2
    print(f"lvmd design: {len(results)} configuration(s); {args.out}/results.csv, results.json", file=sys.stderr)
    best = select(results, reqs) if reqs else None
    if not args.no_plots:
        try:
            from lvmd.design.plots import plot

            paths = plot(results, args.out, best)
            print(f"lvmd design: plots {', '.join(Path(p).name for p in paths)}", file=sys.stderr)
        except ImportError:
            print("lvmd design: no plots: matplotlib is not installed (pip install 'lvmd[design]')", file=sys.stderr)
        except ValueError as e:
            print(f"lvmd design: no plots: {e}", file=sys.stderr)
    if reqs:
        sel = {"require": args.require, "selected": best.to_dict() if best else None}
        Path(args.out, "selection.json").write_text(json.dumps(sel, indent=1))
        if best is None:
            print(f"no configuration meets {args.require}", flush=True)
            return 1
        print(
            f"cheapest configuration meeting {args.require}: no. {best.config}: s = {best.s:g} m "
            f"(δ = {best.delta:.2f} /m²), pA = {100 * best.pA:.1f} %, {best.cost:.1f} €/m², "
            f"sigma_d = {best.sigma_d:.2f} mm, Cvg = {best.Cvg:.1f} %",
            flush=True,
        )
    if args.site_out:
        from lvmd.design.seed001 import layout_site

        chosen = best if reqs else (results[0] if len(results) == 1 else None)
        if chosen is None:
            print(
                "lvmd design: --site-out needs one configuration: give --require, or --only with one number",
                file=sys.stderr,
            )
            return 2
        doc = layout_site(study, chosen, seed=study.seed)
        Path(args.site_out).write_text(
            dump_site_toml(
                doc,
                f"lvmd design: configuration {chosen.config} "
                f"(s = {chosen.s:g} m, pA = {100 * chosen.pA:.1f} %); "
                f"try it: lvmd sim --scenario design --site-in {args.site_out}",
            )
        )
        print(
            f"lvmd design: layout of configuration {chosen.config} ({len(doc['sensor'])} cameras) in {args.site_out}",
            file=sys.stderr,
        )
    return 0
