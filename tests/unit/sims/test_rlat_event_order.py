"""The rotary-laser simulator sends its pulse events in time order, as a receiver node does: the
events of consecutive 50 ms chunks interleave (a revolution's fan pulses come up to a revolution
after its strobe), and appending the chunks sent them up to 20 ms out of order, which the driver's
clock model took for ≈ 18 clock jumps a second."""

from __future__ import annotations

import threading

from sims.rlat import RlatSimulator, default_network


class _Server:
    """The socketcand server's side the simulator uses, keeping the frames."""

    plugged = True

    def __init__(self) -> None:
        self.frames: list[tuple[int, bytes]] = []

    def poll(self) -> None:
        pass

    def frame(self, can_id: int, data: bytes, ts: float) -> None:
        self.frames.append((can_id, data))

    def unplug(self) -> None:
        self.plugged = False


def test_pulse_events_leave_in_time_order():
    server = _Server()
    sim = RlatSimulator(default_network(seed=5), server)
    sim.run(threading.Event(), duration_s=0.6)
    ticks = [int.from_bytes(d[3:8], "little") for cid, d in server.frames if cid == 0x301]
    assert len(ticks) > 200  # ≈ 4 transmitters × 3 pulses × 2 diodes × 50 Hz × 0.6 s
    backwards = [(a, b) for a, b in zip(ticks, ticks[1:]) if b < a]
    assert not backwards, f"{len(backwards)} events earlier than the one before"
