"""The garbage collector of a long-running lvmd process: its start-up objects frozen.

CPython's cyclic collector walks every object it tracks in a full (generation 2) collection, and
a daemon that has imported numpy, scipy, numba and zenoh and compiled its kernels tracks
≈ 75,000 (acquisition) to ≈ 180,000 (fusion) of them. Measured in `benchmarks/pipeline.py`
(workshop-full, 2026-12-18): full collections of 30–54 ms in the running acquisition and fusion
nodes, in which no other thread of the process runs, so every observation and point in flight
waits. The start-up objects live as long as the process, so `freeze_startup_objects` moves them
out of the collector's sight once (`gc.freeze`, after a `gc.collect` so that no garbage is kept),
and later full collections walk only what was made since (the ≈ 5,000 objects of a running node:
under 2 ms). The pipeline's tracked p99 went from 96–827 ms to 45–69 ms (docs/performance.md).

It is process-wide: `Daemon.start` calls it, for the verbs whose process is a daemon (`run`,
`demo`, `record`, `calibrate --live`), and `lvmd sim` before its simulators stream.
"""

from __future__ import annotations

import gc
import logging

log = logging.getLogger("lvmd.daemon")


def freeze_startup_objects() -> int:
    """Collect, then freeze every object the collector tracks now (call once the process has
    started: imports done, kernels compiled, devices and loops made); returns how many."""
    gc.collect()
    gc.freeze()
    n = gc.get_freeze_count()
    log.debug("%d start-up objects frozen out of the garbage collector's full collections", n)
    return n
