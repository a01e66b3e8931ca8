"""Per-read batches (lvmd.batching): a driver that says where its reads end has each read's
observations published at once, from its own thread, as one batch; the flusher's sweep publishes
only what a driver left held, and counts it."""

from __future__ import annotations

import threading
import time

import can

from drivers.can_base import CanDriver
from lvmd import obsbatch
from lvmd.batching import SWEEP_S, DeviceBatcher, Flusher
from tests.unit.lvmd.test_obsbatch_intake import _obs


def _batcher(out, flusher):
    def publish(payload, held):
        out.append((threading.current_thread().name, [o.seq for o in obsbatch.decode(payload)[0]]))

    return DeviceBatcher("dev", publish, flusher, per_read=True)


def test_a_read_is_published_at_once_as_one_batch_from_the_drivers_thread():
    out: list = []
    flusher = Flusher()
    try:
        b = _batcher(out, flusher)
        for s in (1, 2, 3):
            b.add(_obs("s0", s))
        assert out == []  # held until the read is done: no age, no other thread
        b.read_done()
        b.read_done()  # a read that gave nothing publishes nothing
        b.add(_obs("s0", 4))
        b.read_done()
        me = threading.current_thread().name
        assert out == [(me, [1, 2, 3]), (me, [4])]
        assert (b.batches, b.rows, b.swept) == (2, 4, 0)
    finally:
        flusher.stop()


def test_what_a_driver_left_held_is_swept_and_counted():
    out: list = []
    flusher = Flusher()
    try:
        b = _batcher(out, flusher)
        b.add(_obs("s0", 1))  # and no read_done
        t0 = time.monotonic()
        while not out:
            assert time.monotonic() - t0 < 10 * SWEEP_S + 2.0, "the sweep never published the held observation"
            time.sleep(0.005)
        assert time.monotonic() - t0 >= SWEEP_S * 0.9  # not before it is SWEEP_S old
        assert out == [("batch-flush", [1])] and b.swept == 1
    finally:
        flusher.stop()


class _Link:
    def __init__(self) -> None:
        self.events: list = []

    def observation(self, obs) -> None:
        self.events.append(obs)

    def read_done(self) -> None:
        self.events.append("read_done")

    def count(self, counter: str, n: int = 1) -> None:
        pass

    def diag(self, event: str, **fields) -> None:
        self.events.append(event)

    def connected(self, up: bool, reason: str = "") -> None:
        pass


class _Bus:
    """Frames arriving in bursts: a burst is what is there when the driver next asks."""

    def __init__(self, bursts: list[list[int]], stop: threading.Event) -> None:
        self.bursts, self.stop, self.ready = bursts, stop, []

    def recv(self, timeout=None):
        if not self.ready:
            if timeout == 0.0 or not self.bursts:
                if not self.bursts:
                    self.stop.set()
                return None
            self.ready = self.bursts.pop(0)
        return can.Message(arbitration_id=0x181, data=bytes([self.ready.pop(0)]))


class _Echo(CanDriver):
    """One observation per frame (its first byte as `seq`), or a bad frame for 0xFF."""

    def __init__(self, link) -> None:
        self.link, self._read_done = link, link.read_done
        self.io = __import__("drivers.io", fromlist=["LiveIO"]).LiveIO()
        self.device = type("D", (), {"id": "echo"})()

    def handle(self, msg, t_ns):
        if msg.data[0] == 0xFF:
            raise ValueError("bad")
        self.link.observation(msg.data[0])


def test_a_can_driver_publishes_the_frames_received_together_as_one_read():
    link, stop = _Link(), threading.Event()
    drv = _Echo(link)
    drv.session(_Bus([[1, 2, 3], [4], [0xFF, 5]], stop), stop)
    assert link.events == [1, 2, 3, "read_done", 4, "read_done", "bad_frame", 5, "read_done"]
