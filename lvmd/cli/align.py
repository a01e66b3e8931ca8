"""`lvmd align`: the Helmert transformation between two frames from common points, and a site
file carried into the reference frame (docs/calibration.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from lvmd.cli.args import Subparsers, in_file, out_file
from lvmd.errors import UsageError, WireError
from lvmd.siteload import load_site
from lvmd.tables import dump_site_toml


def add_parser(sub: Subparsers) -> None:
    a = sub.add_parser(
        "align",
        help="6/7-parameter Helmert fit between two frames from common points; carry a site into the reference frame",
        description="Fit Y ≈ s R X + t, weighted by both points' covariances, between --points (this "
        "frame) and --reference (the reference frame), lvm.point/1 JSONL matched by target id "
        "(several points of a target are averaged). Prints the transformation with its covariance "
        "(lvm.helmert/1); --site/--site-out carry a site file's sensor poses and pose_cov across.",
    )
    a.add_argument("--points", required=True, help="lvm.point/1 JSONL in this frame")
    a.add_argument("--reference", required=True, help="lvm.point/1 JSONL of the same targets in the reference frame")
    a.add_argument("--scale", action="store_true", help="also fit a scale (7 parameters)")
    a.add_argument("--robust", action="store_true", help="set aside points whose residual fails χ²₃ at 99.9 %%")
    a.add_argument("--out", help="write the transformation (JSON) here instead of stdout")
    a.add_argument("--site", help="a site file in this frame to carry into the reference frame")
    a.add_argument("--site-out", help="with --site: where to write it")
    a.set_defaults(func=run)


def _points(path: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """target → (mean x, covariance of the mean) of the file's points with a position."""
    from lvmd.model import FusedPoint, bounded_lines

    acc: dict[str, list] = {}
    with open(path, encoding="utf-8") as f:
        for lineno, line in bounded_lines(f):
            if line is None or not line.strip():
                continue
            try:
                p = FusedPoint.from_json(line)
            except WireError as e:
                raise UsageError(f"{path}:{lineno}: {e}") from None
            if p.x is not None:
                cov = p.cov if p.cov is not None else np.eye(3) * 1e-6
                acc.setdefault(p.target, []).append((p.x, cov))
    return {k: (np.mean([x for x, _ in v], 0), np.mean([c for _, c in v], 0) / len(v)) for k, v in acc.items()}


def run(args: argparse.Namespace) -> int:
    from lvmd.calibration.align import helmert, transform_pose, transform_pose_cov

    in_file(args.points, "--points")
    in_file(args.reference, "--reference")
    if bool(args.site) != bool(args.site_out):
        raise UsageError("give --site and --site-out together")
    if args.site_out:
        out_file(args.site_out, "--site-out")
    if args.out:
        out_file(args.out, "--out")
    src, ref = _points(args.points), _points(args.reference)
    common = sorted(set(src) & set(ref))
    if len(common) < 3:
        raise UsageError(f"{len(common)} common target(s) in --points and --reference; a fit needs 3")
    X = np.array([src[k][0] for k in common])
    Y = np.array([ref[k][0] for k in common])
    try:
        h = helmert(
            X,
            Y,
            np.array([src[k][1] for k in common]),
            np.array([ref[k][1] for k in common]),
            scale=args.scale,
            robust=args.robust,
        )
    except (ValueError, np.linalg.LinAlgError) as e:
        spread = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
        if spread[1] < 1e-6 * max(spread[0], 1e-300):
            raise UsageError(
                f"the {len(common)} common targets ({', '.join(common)}) lie on one line: the rotation about "
                "it is not determined; add a common target off that line"
            ) from None
        raise UsageError(f"the fit failed: {e}") from None
    doc = h.to_dict()
    doc["targets"] = common
    doc["outlier_targets"] = [common[i] for i in h.outliers]
    text = json.dumps(doc, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    print(
        f"lvmd align: {len(common)} common point(s), s0 = {doc['s0'] if doc['s0'] is None else round(doc['s0'], 3)}, "
        f"outliers {doc['outlier_targets'] or 'none'}",
        file=sys.stderr,
    )
    if args.site:
        site = load_site(args.site)
        site_doc = dict(site.document)
        tables = []
        for table in site_doc.get("sensor", []):
            table = dict(table)
            cfg = site.sensors[table["id"]]
            pos, ang = transform_pose(h, cfg.position, cfg.rotation_angles)
            table["position"] = [float(v) for v in pos]
            if cfg.kind != "distance":
                table["rotation"] = [float(v) for v in ang]
            if cfg.pose_cov is not None:
                table["pose_cov"] = transform_pose_cov(h, cfg.pose_cov, cfg.rotation_angles).tolist()
            tables.append(table)
        site_doc["sensor"] = tables
        Path(args.site_out).write_text(
            dump_site_toml(site_doc, f"Carried into the frame of {args.reference} by lvmd align")
        )
    return 0
