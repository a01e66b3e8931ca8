"""A DeviceLink (drivers.base) that keeps what a driver reports, for driver tests without a daemon."""

from __future__ import annotations


class RecordingLink:
    """A DeviceLink that keeps what a driver reports."""

    def __init__(self) -> None:
        self.obs = []
        self.diags = []
        self.counters: dict[str, int] = {}
        self.states = []

    def observation(self, obs) -> None:
        self.obs.append(obs)

    def diag(self, event, **fields) -> None:
        self.diags.append((event, fields))

    def connected(self, up, reason="") -> None:
        self.states.append((up, reason))

    def count(self, counter, n=1) -> None:
        self.counters[counter] = self.counters.get(counter, 0) + n


def run_driver(drv, seconds: float, join_s: float = 5.0) -> None:
    """Run a driver in its own thread for `seconds` of wall time, then stop it (as the daemon's
    supervisor would) and wait up to `join_s` for it to end."""
    import threading
    import time

    stop = threading.Event()
    th = threading.Thread(target=drv.run, args=(stop,), daemon=True)
    th.start()
    time.sleep(seconds)
    stop.set()
    th.join(join_s)
