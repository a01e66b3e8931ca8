"""`lvmd` as its own process, on free loopback ports (never 7447)."""

from __future__ import annotations

import subprocess
import sys

from lvmd.procs import free_port

__all__ = ["free_port", "start_lvmd"]


def start_lvmd(*args: str) -> subprocess.Popen:
    """`python -m lvmd.cli ARGS` as its own process group (stopped with lvmd.procs.stop_group)."""
    return subprocess.Popen([sys.executable, "-m", "lvmd.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
