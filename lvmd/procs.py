"""Child processes that lvmd starts (the demo's simulator) and stops as a group."""

from __future__ import annotations

import os
import signal
import socket
import subprocess


def stop_group(proc: subprocess.Popen, timeout_s: float = 5.0) -> int | None:
    """SIGTERM the process group of `proc` (started with start_new_session=True), SIGKILL it if it
    has not exited within `timeout_s`; returns the exit status."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout_s)
    return proc.returncode


def free_port() -> int:
    """A TCP port free on loopback now (for test and benchmark endpoints; never the default 7447)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
