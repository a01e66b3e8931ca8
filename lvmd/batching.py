"""An acquisition node's observations as lvm.obsbatch/1 samples (issue 13 item 1).

A device's driver hands its observations one at a time (the `DeviceLink`); a `DeviceBatcher`
gathers them and publishes one batch on `obsbatch/<device>` when `max_rows` are held or the oldest
has waited `max_age_s` (default 1 ms: the observations of one device read). The age is kept by one
`Flusher` thread per node, which sleeps until the earliest deadline of any device, so a device that
goes quiet still has its last observations out within `max_age_s` plus a thread switch.

`obs_wire` of a node (`[zenoh] obs_wire`, `lvmd run --obs-wire`):
- "batch" (the default): batches only;
- "json": lvm.obs/1 JSON on `obs/<sensor>`, one sample per observation (lvmd before issue 13);
- "both": the two; the JSON copies carry the zenoh attachment `lvmd.bus.COPY`, so fusion nodes
  (and lvmd.obsfeed) skip them while any other subscriber sees plain lvm.obs/1 samples;
- "node": the same batches, but when the flusher wakes it flushes every device's held observations
  and publishes their batches together, one lvm.obsnode/1 sample on `obsnode/<node>` (lvmd.obsnode):
  one zenoh sample per flush instead of one per device.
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


class Flusher:
    """One thread that publishes every batcher's held observations when they reach their age.

    With `node_put` (obs_wire "node"), a wake flushes every batcher that holds observations, the
    batches are `collect`ed rather than published one by one, and `node_put(batches)` publishes
    them together."""

    def __init__(self, node_put: Callable[[list[bytes]], None] | None = None) -> None:
        self._heap: list[tuple[float, int, DeviceBatcher]] = []
        self._cv = threading.Condition()
        self._stopped = False
        self.node_put = node_put
        self._collected: list[bytes] = []
        self._collect_lock = threading.Lock()
        self._thread = threading.Thread(target=self._main, name="batch-flush", daemon=True)
        self._thread.start()

    def due(self, batcher: DeviceBatcher, deadline: float) -> None:
        with self._cv:
            first = not self._heap or deadline < self._heap[0][0]
            heapq.heappush(self._heap, (deadline, id(batcher), batcher))
            if first:
                self._cv.notify()

    def _main(self) -> None:
        while True:
            with self._cv:
                while not self._stopped and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cv.wait(None if not self._heap else self._heap[0][0] - time.monotonic())
                if self._stopped:
                    return
                if self.node_put is None:
                    due = [heapq.heappop(self._heap)[2]]
                else:  # the oldest is due: every device's held observations go in this one sample
                    due = [b for _, _, b in self._heap]
                    self._heap.clear()
            for batcher in due:
                try:
                    batcher.flush()
                except Exception:  # a failing publish must not stop the other devices' batches
                    log.exception("publishing a batch of %s failed", batcher.device)
            self._send_collected()

    @property
    def node(self) -> bool:
        """True: batches are collected and published together (obs_wire "node")."""
        return self.node_put is not None

    def collect(self, payload: bytes) -> None:
        """A device's batch for the next node sample (called by its publish, under its lock)."""
        with self._collect_lock:
            self._collected.append(payload)

    def _send_collected(self) -> None:
        if self.node_put is None:
            return
        with self._collect_lock:
            parts, self._collected = self._collected, []
        if parts:
            try:
                self.node_put(parts)
            except Exception:  # counted by the caller's publish; the flusher goes on
                log.exception("publishing %d batch(es) in a node sample failed", len(parts))

    def stop(self) -> None:
        with self._cv:
            self._stopped = True
            self._cv.notify()
        self._thread.join(1.0)
        self._send_collected()  # what the devices' last flushes collected (Daemon.stop)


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
    ) -> None:
        if not 0 < max_rows <= MAX_BATCH_ROWS:
            raise ValueError(f"max_rows must be 1..{MAX_BATCH_ROWS}, got {max_rows}")
        self.device = device
        self.publish = publish
        self.flusher = flusher
        self.max_rows = max_rows
        self.max_age_s = max_age_s
        self._held: list[Observation] = []
        self._lock = threading.Lock()
        self._encoder = DeviceEncoder(device)
        #: Batches and observations published (the status sample shows them).
        self.batches = 0
        self.rows = 0

    def add(self, obs: Observation) -> None:
        with self._lock:
            self._held.append(obs)
            n = len(self._held)
        if n >= self.max_rows:
            self.flush()
        elif n == 1:
            self.flusher.due(self, time.monotonic() + self.max_age_s)

    def flush(self) -> None:
        """Publish what is held (nothing when a full batch went out since the deadline was set).
        The lock is held while publishing, so batches leave in the order of their observations."""
        with self._lock:
            held, self._held = self._held, []
            if not held:
                return
            self.publish(self._encoder.encode(held), held)
            self.batches += 1
            self.rows += len(held)
