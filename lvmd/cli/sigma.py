"""`lvmd sigma`: each sensor's σ̂ from observations of reference positions (book §§6.4.1-6.6.1)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from lvmd.cli.args import Subparsers, in_file, out_file, positive_float
from lvmd.siteload import load_site


def add_parser(sub: Subparsers) -> None:
    sg = sub.add_parser(
        "sigma",
        help="estimate each sensor's σ̂ from observations of reference positions",
        description="Calibration-phase σ̂ (book §§6.4.1/6.5.1/6.6.1): lvm.obs/1 JSONL on stdin, "
        "reference positions (lvm.point/1 lines: a tracker's points, an artefact, or "
        "`lvmd watch --what truth --json` of a simulator) in --reference. Prints the "
        "lvm.sigma/1 artefact (per sensor and component: M, mean, zero-mean RMS σ̂, "
        "SD, χ² normality test) and a table on stderr.",
    )
    sg.add_argument("--site", required=True, help="site file")
    sg.add_argument("--reference", required=True, help="JSONL of reference positions (target, t_ns, x)")
    sg.add_argument(
        "--max-dt",
        type=positive_float,
        default=0.002,
        help="largest time between an observation and its reference, s (default 0.002)",
    )
    sg.add_argument("--out", help="write the artefact here instead of stdout")
    sg.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lvmd.diagnostics.sigma_estimate import estimate

    site = load_site(args.site)
    in_file(args.reference, "--reference")
    if args.out:
        out_file(args.out, "--out")
    with open(args.reference, encoding="utf-8") as ref:
        art = estimate(site, sys.stdin, ref, max_dt_s=args.max_dt, errors=sys.stderr)
    art["provenance"] = {"reference": os.path.abspath(args.reference), "site_file": os.path.abspath(args.site)}
    text = json.dumps(art, indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    print(f"{'sensor':<12} {'comp':<6} {'M':>6} {'mean':>12} {'sigma_hat':>12} {'GOF p':>7}", file=sys.stderr)
    for sid, comps in art["sensors"].items():
        for c, st in comps.items():
            p = "-" if st["gof_p"] is None else f"{st['gof_p']:.3f}"
            print(f"{sid:<12} {c:<6} {st['n']:>6} {st['mean']:>12.4g} {st['sigma_hat']:>12.4g} {p:>7}", file=sys.stderr)
    print(f"skipped: {json.dumps(art['skipped'])}", file=sys.stderr)
    return 0 if art["sensors"] else 1
