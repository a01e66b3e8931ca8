"""`lvmd VERB …`: the parser made of one module per verb, and the one place errors become exit codes."""

from __future__ import annotations

import argparse
import logging
import sys

from lvmd import __version__
from lvmd.cli import (
    align,
    calibrate,
    certs,
    demo,
    design,
    devices,
    drivers,
    fuse,
    record,
    replay,
    router,
    run,
    sigma,
    signals,
    sim,
    view,
    watch,
)
from lvmd.cli.console import setup_logging
from lvmd.errors import LvmdError

log = logging.getLogger("lvmd")

# The order of `lvmd --help`.
VERBS = (
    *(run, sim, demo, view, watch, devices, fuse, record, replay),
    *(sigma, calibrate, align, design, router, certs, drivers),
)


def build_parser() -> argparse.ArgumentParser:
    """The whole command line: the global options, then each verb module's `add_parser`."""
    p = argparse.ArgumentParser(prog="lvmd", description="Distributed Large-Volume Metrology daemon and tools.")
    p.add_argument("--version", action="version", version=f"lvmd {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=1, help="more log output (-vv for debug)")
    p.add_argument(
        "--log",
        choices=["auto", "stderr", "journal"],
        default="auto",
        help="where logs go: journald (structured fields LVMD_SITE, LVMD_DEVICE, ...) or stderr; "
        "auto (default): journald when systemd runs lvmd, else stderr",
    )
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB")
    for verb in VERBS:
        verb.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse, run the verb, and turn what it raises into one line and an exit status:
    2 for a usage, site, bus or file error; 128 + the signal for a SIGINT or SIGTERM that stopped a
    verb which does not stop by itself (130 for Ctrl-C); 70 for a bug (with -vv the traceback).
    Called in-process (with `argv`), it puts the signal handlers back as they were on return."""
    restore = signals.install()
    try:
        return _main(argv)
    finally:
        if restore is not None and argv is not None:
            restore()


def _main(argv: list[str] | None) -> int:
    if signals.received:  # a signal while the verbs were imported (lvmd.cli.signals)
        return signals.exit_status()
    signals.allow_raise()
    try:
        args = build_parser().parse_args(argv)
        long_running = getattr(args, "long_running", False)
        if long_running is True or (callable(long_running) and long_running(args)):
            signals.take_over()  # before the verb's own imports: they must not see KeyboardInterrupt
        setup_logging(args.verbose, args.log)
    except KeyboardInterrupt:
        return signals.exit_status()
    if signals.received and not signals.taken_over():
        return signals.exit_status()
    try:
        return args.func(args)
    except LvmdError as e:
        print(f"lvmd {args.verb}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return signals.exit_status()
    except BrokenPipeError:  # output piped into `head` and the like
        return 0
    except OSError as e:  # a file or directory that cannot be made, read or written
        where = f"{e.filename}: " if e.filename else ""
        print(f"lvmd {args.verb}: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except Exception as e:  # a bug still ends in one line; -vv shows where
        log.debug("internal error", exc_info=True)
        print(
            f"lvmd {args.verb}: internal error, please report it: {type(e).__name__}: {e} "
            "(run with -vv for the traceback)",
            file=sys.stderr,
        )
        return 70
