"""An acquisition node's observations as lvm.obsbatch/1 samples (issue 13 item 1).

A device's driver hands its observations one at a time (the `DeviceLink`); a `DeviceBatcher`
gathers them and publishes one batch on `obsbatch/<device>`:
- for a driver that says where its reads end (`Driver.publishes_per_read`: every driver of lvmd
  does), when it has handed one read's observations (`read_done`: a frame, a report, a reply),
  in the driver's own thread; nothing waits for an age, and no other thread is woken. One
  `Flusher` sweep every `SWEEP_S` publishes what such a device still holds after `SWEEP_S` (a
  driver that did not say its read was done): counted as `swept`, it should stay 0;
- for any other driver, when the oldest held observation has waited `max_age_s` (default 1 ms);
  the `Flusher` thread sleeps until the earliest deadline of any such device;
- either way at once when `max_rows` are held.

Per read and not by age because a thread switch per batch cost more than the batch: the flusher
thread of workshop-full took 20–27 % of a core and ≈ 5,000 context switches a second for ≈ 1,500
batches (docs/performance.md, "Issue 13, a fifth session").

`obs_wire` of a node (`[zenoh] obs_wire`, `lvmd run --obs-wire`):
- "batch" (the default): batches only;
- "json": lvm.obs/1 JSON on `obs/<sensor>`, one sample per observation (lvmd before issue 13);
- "both": the two; the JSON copies carry the zenoh attachment `lvmd.bus.COPY`, so fusion nodes
  (and lvmd.obsfeed) skip them while any other subscriber sees plain lvm.obs/1 samples.
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections.abc import Callable

from lvmd.batch_encoder import DeviceEncoder
from lvmd.model import Observation
from lvmd.obsbatch import MAX_BATCH_ROWS

log = logging.getLogger("lvmd.daemon")

#: Observations held at most before a batch is published, and the longest an observation waits.
DEFAULT_MAX_ROWS = 256
DEFAULT_MAX_AGE_S = 0.001
#: How often the flusher looks for per-read batches a driver left held, and how old they must be.
SWEEP_S = 0.05


class Flusher:
    """One thread that publishes every batcher's held observations when they reach their age, and
    sweeps the per-read batchers for what a driver left held."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, DeviceBatcher]] = []
        self._per_read: list[DeviceBatcher] = []
        self._next_sweep = time.monotonic() + SWEEP_S
        self._cv = threading.Condition()
        self._stopped = False
        self._thread = threading.Thread(target=self._main, name="batch-flush", daemon=True)
        self._thread.start()

    def due(self, batcher: DeviceBatcher, deadline: float) -> None:
        with self._cv:
            first = not self._heap or deadline < self._heap[0][0]
            heapq.heappush(self._heap, (deadline, id(batcher), batcher))
            if first:
                self._cv.notify()

    def watch(self, batcher: DeviceBatcher) -> None:
        """Sweep `batcher` (a per-read one) every SWEEP_S."""
        with self._cv:
            self._per_read.append(batcher)
            self._cv.notify()

    def _next(self) -> list[DeviceBatcher] | None:
        """Wait for the next deadline or sweep; the batchers to flush then (None once stopped)."""
        with self._cv:
            while not self._stopped:
                now = time.monotonic()
                if self._heap and self._heap[0][0] <= now:
                    return [heapq.heappop(self._heap)[2]]
                if self._per_read and now >= self._next_sweep:
                    self._next_sweep = now + SWEEP_S
                    return [b for b in self._per_read if b.held_since(now - SWEEP_S)]
                wake = [self._heap[0][0]] if self._heap else []
                if self._per_read:
                    wake.append(self._next_sweep)
                self._cv.wait(min(wake) - now if wake else None)
            return None

    def _main(self) -> None:
        while (batchers := self._next()) is not None:
            for batcher in batchers:
                try:
                    batcher.flush(swept=batcher.per_read)
                except Exception:  # a failing publish must not stop the other devices' batches
                    log.exception("publishing a batch of %s failed", batcher.device)
        # stopped: what is still held goes out with the nodes' own flush at stop

    def stop(self) -> None:
        with self._cv:
            self._stopped = True
            self._cv.notify()
        self._thread.join(1.0)


class DeviceBatcher:
    """The observations of one device, published as batches through `publish(payload, observations)`.
    Thread-safe: the driver's thread adds, the flusher's publishes."""

    def __init__(
        self,
        device: str,
        publish: Callable[[bytes, list[Observation]], None],
        flusher: Flusher,
        max_rows: int = DEFAULT_MAX_ROWS,
        max_age_s: float = DEFAULT_MAX_AGE_S,
        per_read: bool = False,
    ) -> None:
        if not 0 < max_rows <= MAX_BATCH_ROWS:
            raise ValueError(f"max_rows must be 1..{MAX_BATCH_ROWS}, got {max_rows}")
        self.device = device
        self.publish = publish
        self.flusher = flusher
        self.max_rows = max_rows
        self.max_age_s = max_age_s
        #: published at each `read_done` of its driver, not by age (module docstring)
        self.per_read = per_read
        self._held: list[Observation] = []
        self._since = 0.0
        self._lock = threading.Lock()
        self._encoder = DeviceEncoder(device)
        #: Batches and observations published (the status sample shows them), and the batches the
        #: sweep published (a per-read driver that did not say a read was done).
        self.batches = 0
        self.rows = 0
        self.swept = 0
        if per_read:
            flusher.watch(self)

    def add(self, obs: Observation) -> None:
        with self._lock:
            self._held.append(obs)
            n = len(self._held)
        if n >= self.max_rows:
            self.flush()
        elif n == 1:
            if self.per_read:
                self._since = time.monotonic()  # for the sweep only
            else:
                self.flusher.due(self, time.monotonic() + self.max_age_s)

    def read_done(self) -> None:
        """The driver handed one read's observations: publish them (per-read batchers)."""
        if self._held:  # only the driver's thread adds: a read without observations costs no lock
            self.flush()

    def held_since(self, t: float) -> bool:
        """Whether observations are held since before monotonic time `t`."""
        return bool(self._held) and self._since <= t

    def flush(self, swept: bool = False) -> None:
        """Publish what is held (nothing when a full batch went out since the deadline was set).
        The lock is held while publishing, so batches leave in the order of their observations."""
        with self._lock:
            held, self._held = self._held, []
            if not held:
                return
            self.publish(self._encoder.encode(held), held)
            self.batches += 1
            self.rows += len(held)
            self.swept += swept
