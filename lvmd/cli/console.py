"""What a verb shows a person: logging set-up, a fused point as one line (signals: lvmd.cli.signals)."""

from __future__ import annotations

import logging
import os
import sys
from datetime import datetime


def setup_logging(verbose: int, target: str = "auto") -> None:
    """stderr, or journald with structured fields (lvmd.service) under systemd or with --log journal."""
    from lvmd import service

    level = max(logging.WARNING - 10 * verbose, logging.DEBUG)
    if service.journal_wanted(target):
        logging.basicConfig(level=level, handlers=[service.JournalHandler(os.environ.get("SYSLOG_IDENTIFIER", "lvmd"))])
    else:
        logging.basicConfig(
            level=level,
            stream=sys.stderr,
            format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
            datefmt="%H:%M:%S",
        )
    # python-can's socketcand client warns on every frame split across two TCP reads (normal)
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)


def journal_fields(**fields: str) -> None:
    """Add fields (LVMD_SITE, LVMD_ROLE) to every journald entry from now on."""
    from lvmd.service import JournalHandler

    for h in logging.getLogger().handlers:
        if isinstance(h, JournalHandler):
            h.set_fields(**fields)


def format_point(p, truth=None) -> str:
    """One terminal line for a fused point: mm, U(k=2) = 2√tr Σ (book eq. 8.90), sensors, verdict."""
    ts = datetime.fromtimestamp(p.t_ns / 1e9).strftime("%H:%M:%S.%f")[:-3]
    if p.x is None:
        failed = ", ".join(f"{c.name}" for c in p.checks if not c.passed)
        return f"{ts}  {p.target:<3} no point            {p.n_obs:2d} obs  {p.verdict.upper()} ({failed})"
    x = p.x * 1000
    u = p.expanded_uncertainty()
    U = float("nan") if u is None else u * 1000
    errors = [c.name for c in p.checks if not c.passed and "warning only" not in c.detail]
    warned = [c.name for c in p.checks if not c.passed and "warning only" in c.detail]
    # a tracked point is a filter's state after many observations (docs/fusion-modes.md), not an epoch's
    used = "tracked        " if p.method == "tracked" else f"{len(p.sensors):2d} sensors {p.n_obs:2d} obs"
    line = (
        f"{ts}  {p.target:<3} x={x[0]:8.1f} y={x[1]:8.1f} z={x[2]:8.1f} mm  U(k=2)={U:5.1f} mm  "
        f"{used}  {p.verdict.upper()}"
    )
    if errors:
        line += f" ({', '.join(errors)})"
    if warned:
        line += f" [warning: {', '.join(warned)}]"
    return line
