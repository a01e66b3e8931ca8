"""One thread that waits on many devices' streams at once (issue 13: "threads, not work").

A node with a thread per device pays for every read twice: the thread's wake-up, and its wait for
the interpreter lock that the other nineteen threads hold in turn (docs/performance.md, "Issue 13,
a fifth session": ≈ 16 context switches per observation). A driver whose transport has a file
descriptor (a TCP socket, a serial port or pty on POSIX) can instead hand its steady stream to the
node's `Reactor`: one `selectors` loop that wakes once for every stream that has bytes, and calls
each one's `on_readable` in turn. The driver's own thread stays for what is slow or rare (opening,
initialising, reconnecting, its silence timeouts) and waits on `Watch.wait`.

Rules for `on_readable`: read what is there without blocking, parse it, hand the observations to
the link, return. It runs in the reactor's thread, so a slow callback delays every other stream.
An exception ends that watch only (`Watch.error`); the driver's thread raises it, so a lost
stream is reconnected by the driver's usual loop.

Transports without a descriptor (hidapi, the recorder's taps, a replay) keep the thread path:
`LiveIO.reactor` is None there.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger("lvmd.daemon")

#: How long `Watch.close` waits for the reactor to let go of a descriptor.
CLOSE_TIMEOUT_S = 2.0


class Watch:
    """One stream registered with a `Reactor`."""

    def __init__(self, reactor: Reactor, fileobj: Any, on_readable: Callable[[], None], name: str) -> None:
        self.reactor = reactor
        self.fileobj = fileobj
        self.on_readable = on_readable
        self.name = name
        #: The exception that ended this watch (raised again by `wait` in the driver's thread).
        self.error: BaseException | None = None
        self._ended = threading.Event()
        self._released = threading.Event()

    def wait(self, timeout_s: float) -> bool:
        """Wait up to `timeout_s` for the watch to end; raises the callback's exception if it did."""
        ended = self._ended.wait(timeout_s)
        if self.error is not None:
            raise self.error
        return ended

    def close(self) -> None:
        """Unregister; returns once the reactor no longer calls `on_readable` (the driver may then
        close the descriptor: a number reused by another device is never read for this one)."""
        self._ended.set()
        if self._released.is_set():
            return
        self.reactor._request("remove", self)
        if threading.current_thread() is not self.reactor._thread:
            self._released.wait(CLOSE_TIMEOUT_S)


class Reactor:
    """A `selectors` loop in one daemon thread; `watch` and `Watch.close` may be called from any
    thread (they go through a queue and a wake-up socket, so the loop is the only user of the
    selector)."""

    def __init__(self, name: str = "io-reactor") -> None:
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._lock = threading.Lock()
        self._requests: list[tuple[str, Watch]] = []
        self._stopped = False
        #: Wake-ups of the loop and callbacks run (a node's status can show how much each wake served).
        self.counters = {"wakeups": 0, "callbacks": 0, "errors": 0}
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)
        self._thread.start()

    def watch(self, fileobj: Any, on_readable: Callable[[], None], name: str = "") -> Watch:
        """Call `on_readable()` in the reactor's thread whenever `fileobj` (an object with
        `fileno()`, or a descriptor) has bytes to read."""
        w = Watch(self, fileobj, on_readable, name)
        self._request("add", w)
        return w

    def _request(self, op: str, w: Watch) -> None:
        with self._lock:
            if self._stopped:
                w._ended.set()
                w._released.set()
                return
            self._requests.append((op, w))
        with contextlib.suppress(BlockingIOError):  # the wake-up socket is full: the loop is awake anyway
            self._wake_w.send(b"\0")

    def _apply_requests(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except BlockingIOError:
            pass
        with self._lock:
            requests, self._requests = self._requests, []
        for op, w in requests:
            if op == "add" and not w._ended.is_set():
                try:
                    self._sel.register(w.fileobj, selectors.EVENT_READ, w)
                except (ValueError, OSError, KeyError) as e:  # closed already, or registered twice
                    self._end(w, e)
            else:
                self._release(w)

    def _release(self, w: Watch) -> None:
        try:
            if self._sel.get_map().get(w.fileobj) is not None:
                self._sel.unregister(w.fileobj)
        except (ValueError, OSError, KeyError):  # its descriptor was closed under it
            pass
        w._released.set()

    def _end(self, w: Watch, e: BaseException) -> None:
        w.error = e
        w._ended.set()
        self._release(w)

    def _main(self) -> None:
        while True:
            try:
                events = self._sel.select()
            except (OSError, ValueError):  # a descriptor closed before its watch was removed
                events = []
                self._drop_closed()
            if self._stopped:
                break
            self.counters["wakeups"] += 1
            for key, _ in events:
                w = key.data
                if w is None:
                    self._apply_requests()
                    continue
                if w._ended.is_set():
                    continue
                self.counters["callbacks"] += 1
                try:
                    w.on_readable()
                except BaseException as e:  # ends this stream only; its driver raises it
                    self.counters["errors"] += 1
                    self._end(w, e)
        for key in list(self._sel.get_map().values()):
            if key.data is not None:  # the node is stopping: its drivers' waits end
                key.data._ended.set()
                key.data._released.set()
        self._sel.close()

    def _drop_closed(self) -> None:
        for key in list(self._sel.get_map().values()):
            w = key.data
            if w is None:
                continue
            try:
                fd = w.fileobj if isinstance(w.fileobj, int) else w.fileobj.fileno()
            except (OSError, ValueError) as e:
                self._end(w, e)
                continue
            if fd < 0:
                self._end(w, OSError(f"{w.name}: descriptor closed"))

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
            requests, self._requests = self._requests, []
        for _, w in requests:
            w._ended.set()
            w._released.set()
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")
        self._thread.join(CLOSE_TIMEOUT_S)
        if not self._thread.is_alive():
            self._wake_r.close()
            self._wake_w.close()
