"""`lvmd router`: a zenoh router for a multi-host site (TLS, users, access control)."""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

from lvmd.cli.args import Subparsers, positive_float
from lvmd.cli.console import journal_fields
from lvmd.cli.signals import stop_event


def _router_acl(args, site: str) -> dict | None:
    """--roles/--acl FILE: lvmd roles (TOML) made into zenoh access control, or zenoh's own
    `access_control` block (JSON5, read by zenoh's parser) used as it is."""
    from lvmd.bus import access_control_from_json5
    from lvmd.security import acl_config, load_roles

    path = args.acl or args.roles
    if path is None:
        return None
    if path.endswith(".toml"):
        try:
            return acl_config(load_roles(path), site)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: not valid TOML: {e}") from None
    return access_control_from_json5(Path(path).read_text(encoding="utf-8"), path)


def add_parser(sub: Subparsers) -> None:
    ro = sub.add_parser(
        "router",
        help="run a zenoh router for a multi-host site (TLS, users, access control)",
        description="A zenoh session in router mode (zenohd with the same settings works in its "
        "place). --tls DIR uses DIR/ca.pem and DIR/<name>.pem/.key from `lvmd certs`; "
        "--users is zenoh's user:password dictionary; --roles a TOML of user lists "
        "per role (acquire, fuse, observe, sim) turned into a default-deny access "
        "control (docs/operations.md).",
    )
    ro.add_argument("--listen", action="append", required=True, help="endpoint, e.g. tls/0.0.0.0:7447 (repeatable)")
    ro.add_argument("--connect", action="append", help="other routers to join (repeatable)")
    ro.add_argument("--tls", metavar="DIR", help="certificate directory")
    ro.add_argument("--name", default="router", help="certificate name in --tls DIR (default router)")
    ro.add_argument("--mtls", action="store_true", help="require client certificates too")
    ro.add_argument("--users", metavar="FILE", help="user:password lines (zenoh usrpwd dictionary)")
    ro.add_argument("--roles", metavar="FILE", help="roles TOML → access control (needs --users)")
    ro.add_argument(
        "--acl",
        metavar="FILE",
        help="access control: a roles TOML (as --roles) or zenoh's own access_control block (JSON5)",
    )
    ro.add_argument(
        "--print-config",
        action="store_true",
        help="print the zenoh configuration (JSON) and exit: `zenohd -c FILE` runs the same router",
    )
    ro.add_argument("--site", help="restrict the access control to this site's keys (default: every site)")
    ro.add_argument("--duration", type=positive_float, help="stop after this many seconds")
    ro.set_defaults(func=run, long_running=True)  # signals stop it (lvmd.cli.signals)


def run(args: argparse.Namespace) -> int:
    from lvmd.bus import config_document, open_router
    from lvmd.site import ZenohSettings

    settings = ZenohSettings(mode="router", listen=list(args.listen), connect=list(args.connect or []))
    if args.tls:
        d = Path(args.tls).resolve()  # absolute: the printed config must work from anywhere
        settings.tls = {
            "root_ca": str(d / "ca.pem"),
            "certificate": str(d / f"{args.name}.pem"),
            "private_key": str(d / f"{args.name}.key"),
            "mtls": args.mtls,
        }
        missing = [v for v in settings.tls.values() if isinstance(v, str) and not Path(v).exists()]
        if missing:
            print(
                f"lvmd router: missing {', '.join(missing)} (make them with `lvmd certs --out {args.tls} "
                f"--names {args.name},...`)",
                file=sys.stderr,
            )
            return 2
    if args.acl and args.roles:
        print("lvmd router: give --acl or --roles, not both", file=sys.stderr)
        return 2
    try:
        acl = _router_acl(args, args.site or "*")
    except (OSError, ValueError) as e:
        print(f"lvmd router: {e}", file=sys.stderr)
        return 2
    if acl is not None and not args.users:
        print("lvmd router: access control needs --users (its rules match authenticated user names)", file=sys.stderr)
        return 2
    users = str(Path(args.users).resolve()) if args.users else None
    if users and not Path(users).is_file():
        print(f"lvmd router: --users {args.users}: no such file", file=sys.stderr)
        return 2
    doc = config_document(settings, users_file=users, acl=acl)
    if args.print_config:
        print(doc.text())  # for `zenohd -c FILE`: the same settings, zenoh's own router
        return 0
    from lvmd import service

    stop = stop_event()
    journal_fields(site=args.site or "", role="router")
    session = open_router(doc, args.listen)
    service.notify("READY=1", f"STATUS=listening on {', '.join(args.listen)}")
    print(
        f"lvmd router: listening on {', '.join(args.listen)}"
        + (", TLS" if args.tls else "")
        + (", user/password" if args.users else "")
        + (", access control" if acl else "")
        + "; Ctrl-C stops",
        file=sys.stderr,
        flush=True,
    )
    try:
        stop.wait(args.duration)
    finally:
        service.notify("STOPPING=1")
        session.close()
        print("lvmd router: stopped", file=sys.stderr, flush=True)
    return 0
