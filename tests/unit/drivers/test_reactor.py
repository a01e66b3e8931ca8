"""drivers.reactor: one thread reading many streams; a failing stream ends alone; close means the
callback is no longer called; stop ends every watch."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from drivers.reactor import Reactor


def _until(cond, timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


@pytest.fixture
def reactor():
    r = Reactor()
    yield r
    r.stop()


def _reader(sock: socket.socket, got: list[bytes], threads: set[str]):
    sock.setblocking(False)

    def on_readable() -> None:
        threads.add(threading.current_thread().name)
        got.append(sock.recv(4096))

    return on_readable


def test_streams_are_read_in_the_reactor_thread(reactor):
    pairs = [socket.socketpair() for _ in range(3)]
    got: list[list[bytes]] = [[] for _ in pairs]
    threads: set[str] = set()
    watches = [reactor.watch(b, _reader(b, g, threads), f"s{i}") for i, ((_, b), g) in enumerate(zip(pairs, got))]
    for i, (a, _) in enumerate(pairs):
        a.sendall(b"x" * (i + 1))
    assert _until(lambda: all(g for g in got))
    assert [b"".join(g) for g in got] == [b"x", b"xx", b"xxx"]
    assert threads == {"io-reactor"}
    assert reactor.counters["callbacks"] >= 3 and reactor.counters["errors"] == 0
    for w in watches:
        w.close()
    for a, b in pairs:
        a.close()
        b.close()


def test_a_failing_stream_ends_alone_and_its_driver_gets_the_error(reactor):
    (a1, b1), (a2, b2) = socket.socketpair(), socket.socketpair()
    got: list[bytes] = []

    def bad() -> None:
        b1.recv(4096)
        raise OSError("report stream closed")

    w_bad = reactor.watch(b1, bad, "bad")
    w_ok = reactor.watch(b2, _reader(b2, got, set()), "ok")
    a1.sendall(b"1")
    with pytest.raises(OSError, match="report stream closed"):
        w_bad.wait(2.0)
    a2.sendall(b"still here")
    assert _until(lambda: b"".join(got) == b"still here")
    assert not w_ok.wait(0.01)  # the other stream's watch goes on
    assert reactor.counters["errors"] == 1
    for s in (a1, b1, a2, b2):
        s.close()


def test_after_close_the_callback_is_not_called(reactor):
    a, b = socket.socketpair()
    calls: list[bytes] = []
    w = reactor.watch(b, _reader(b, calls, set()), "s")
    a.sendall(b"one")
    assert _until(lambda: calls)
    w.close()
    n = len(calls)
    a.sendall(b"two")  # unread: nobody may get it now
    time.sleep(0.1)
    assert len(calls) == n
    assert b.recv(4096) == b"two"
    a.close()
    b.close()


def test_stop_ends_every_watch():
    r = Reactor()
    a, b = socket.socketpair()
    w = r.watch(b, lambda: None, "s")
    time.sleep(0.05)
    r.stop()
    assert w.wait(1.0) is True
    w.close()  # closing after the stop returns at once
    late = r.watch(b, lambda: None, "late")  # a watch asked for after the stop has ended already
    assert late.wait(0.0) is True
    a.close()
    b.close()


def test_a_closed_descriptor_is_an_error_of_its_watch(reactor):
    a, b = socket.socketpair()
    b.close()
    w = reactor.watch(b, lambda: None, "closed")
    with pytest.raises((ValueError, OSError)):
        w.wait(2.0)
    a.close()
