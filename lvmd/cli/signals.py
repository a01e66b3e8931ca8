"""SIGINT and SIGTERM, any number of them at any moment, stop a verb cleanly.

A Python signal handler runs in the main thread between two bytecodes, possibly while that thread
holds a lock: inside `threading.Event.set()`, say, which holds the event's condition lock, so a
handler that called `set()` itself waited for ever on a second signal (a burst of SIGTERMs from
`timeout`, a shell's process-group kill or systemd's control-group kill). Here the handler takes no
lock: it appends the signal to a list (atomic) and returns. The C-level handler also writes the
signal's number to a pipe (`signal.set_wakeup_fd`) even while the main thread is blocked in C code,
and a watcher thread that reads the pipe sets the verbs' stop events outside any signal context.

Three phases. While lvmd imports its verbs (from `install()` to `allow_raise()` or
`take_over()`), a signal is only recorded, and lvmd.cli.main exits with 128 + its number once
the imports are done: raised inside an import, KeyboardInterrupt can be turned into another error
by a C extension (CI saw numpy's "Importing the numpy C-extensions failed"). Then a verb that
stops by itself (`lvmd fuse`, `lvmd design`) gets KeyboardInterrupt on the first signal, as
Ctrl-C does in any Python program. A long-running verb takes signals over (`take_over()`, and
`stop_event()` for the event it waits on): every signal then sets its stop events. This module
imports nothing heavy, so `python -m lvmd.cli` installs it before the verbs' imports.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

#: the signals received since install(), in order (list.append: no lock taken in the handler)
received: list[int] = []
_events: list[threading.Event] = []
_events_lock = threading.Lock()  # taken by verbs and the watcher, never in a handler
_installed = False
#: "record" (the imports), "raise" (a verb that stops by itself) or "flag" (taken over, or exiting)
_mode = "record"


def _handler(signum: int, frame: object) -> None:
    first = not received
    received.append(signum)
    if first and _mode == "raise":
        raise KeyboardInterrupt


def _watch(read_fd: int) -> None:
    """Set every stop event on each byte the C-level handler writes (thread `signals`)."""
    while True:
        try:
            if not os.read(read_fd, 64):
                return
        except InterruptedError:
            continue
        except OSError:
            return
        if _mode == "flag":
            with _events_lock:
                for ev in _events:
                    ev.set()


def install() -> Callable[[], None] | None:
    """Install the handlers (main thread only; elsewhere nothing happens and None is returned);
    returns a function that puts back what was there before (for in-process callers)."""
    global _installed
    if _installed or threading.current_thread() is not threading.main_thread():
        return None
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)  # a full pipe must never block the C handler
    old_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    for s in STOP_SIGNALS:
        signal.signal(s, _handler)
    _installed = True
    threading.Thread(target=_watch, args=(read_fd,), name="signals", daemon=True).start()

    def restore() -> None:
        global _installed
        for s, h in previous.items():
            signal.signal(s, h)
        signal.set_wakeup_fd(old_fd)
        with contextlib.suppress(OSError):
            os.close(write_fd)  # the watcher reads end-of-file and returns
        with _events_lock:
            _events.clear()
        received.clear()
        _installed = False
        _set_mode("record")

    return restore


def _set_mode(mode: str) -> None:
    global _mode
    _mode = mode


def allow_raise() -> None:
    """A verb that stops by itself runs now: the first signal raises KeyboardInterrupt."""
    if _mode == "record":
        _set_mode("raise")


def take_over() -> None:
    """A long-running verb runs now: signals set its stop events (stop_event), never raise."""
    _set_mode("flag")


def stop_event() -> threading.Event:
    """A long-running verb takes signals over: from now on every SIGINT/SIGTERM sets the returned
    event (and only that), which the verb waits on to stop with its usual summary."""
    install()
    ev = threading.Event()
    with _events_lock:
        _events.append(ev)
    take_over()
    if received:  # a signal that came in while the verb was taking over
        ev.set()
    return ev


#: The interpreter's own exit (zenoh's and numpy's finalizers, non-daemon threads) after a verb
#: returned is cut short after this long: SIGALRM's default action ends the process.
EXIT_GRACE_S = 10


def exiting() -> None:
    """The verb has returned (and said so): further SIGINT/SIGTERM are ignored while the interpreter
    exits. Python's finalization would otherwise put the default actions back, and a signal of the
    same burst arriving then would kill the process instead of letting it exit with its status.
    A finalization that hangs is ended by SIGALRM after EXIT_GRACE_S."""
    if threading.current_thread() is not threading.main_thread():
        return
    _set_mode("flag")
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.alarm(EXIT_GRACE_S)


def exit_status() -> int:
    """128 + the first signal's number (130 for Ctrl-C, 143 for SIGTERM); 130 when none was received."""
    return 128 + (received[0] if received else signal.SIGINT)


def taken_over() -> bool:
    """Whether a long-running verb has taken signals over."""
    return _mode == "flag"
