"""The garbage collector of a long-running lvmd process: its start-up objects frozen.

CPython's cyclic collector walks every object it tracks in a full (generation 2) collection, and
a daemon that has imported numpy, scipy, numba and zenoh and compiled its kernels tracks
≈ 75,000 (acquisition) to ≈ 180,000 (fusion) of them. Measured in `benchmarks/pipeline.py`
(workshop-full, 2026-12-18): five full collections a minute in the fusion node, 30–54 ms each, in
which no other thread of the process runs, so every observation and point in flight waits; that is
the size of the pipeline's p99. The start-up objects live as long as the process, so
`freeze_startup_objects` moves them out of the collector's sight once (`gc.freeze`, after a
`gc.collect` so that no garbage is kept), and later full collections walk only what was made since.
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
