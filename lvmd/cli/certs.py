"""`lvmd certs`: a test CA and certificates for TLS links."""

from __future__ import annotations

import argparse
import subprocess
import sys

from lvmd.cli.args import Subparsers, out_dir
from lvmd.errors import UsageError


def add_parser(sub: Subparsers) -> None:
    ce = sub.add_parser("certs", help="make a test CA and certificates for TLS links (openssl)")
    ce.add_argument("--out", required=True, help="directory")
    ce.add_argument("--names", required=True, help="comma-separated names, e.g. router,acq-1,fus-1")
    ce.add_argument(
        "--san",
        help="more subject alternative names for every certificate, e.g. "
        "DNS:router.hall,IP:10.0.0.5 (a node verifies the name or address it connects to)",
    )
    ce.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lvmd.security import make_certs

    if not [n for n in args.names.split(",") if n.strip()]:
        raise UsageError("--names: expected at least one certificate name, e.g. router,acq-1")
    out_dir(args.out, "--out")
    try:
        made = make_certs(
            args.out, [n for n in args.names.split(",") if n], extra_san=[x for x in (args.san or "").split(",") if x]
        )
    except (OSError, ValueError, subprocess.CalledProcessError) as e:
        print(f"lvmd certs: {e}", file=sys.stderr)
        return 2
    print(f"lvmd certs: CA {args.out}/ca.pem; " + ", ".join(f"{n}.pem/{n}.key" for n in made), file=sys.stderr)
    return 0
