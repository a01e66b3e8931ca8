"""Child processes that lvmd starts (the demo's simulator) and stops as a group."""

from __future__ import annotations

import os
import signal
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
