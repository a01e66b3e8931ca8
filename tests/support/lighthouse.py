"""What the Lighthouse end-to-end tests share."""

from __future__ import annotations

import time


def wait_calibrated(obs: list, lock, stations: set[str], deadline: float) -> float | None:
    """Wait (until time.monotonic() ≥ deadline) for an observation of every station in `stations`
    without the `uncalibrated-station` flag in `obs` (a list of (arrival, Observation) that a
    subscriber fills under `lock`); the arrival of the last station's first one, None at the deadline."""
    first: dict[str, float] = {}
    k = 0
    while time.monotonic() < deadline:
        with lock:
            new = obs[k:]
            k = len(obs)
        for t, o in new:
            if o.sensor in stations and "uncalibrated-station" not in o.flags:
                first.setdefault(o.sensor, t)
        if stations <= first.keys():
            return max(first.values())
        time.sleep(0.1)
    return None
