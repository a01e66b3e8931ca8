"""Issue 34 item 5: any number of SIGINT/SIGTERM, at any moment, end every long-running verb within
2 s with its usual summary. Each verb runs as its own process (zenoh on free loopback ports); a
burst of six signals (SIGTERM and SIGINT at random, 0-30 ms apart, a fixed seed per verb) arrives
either during its start-up or once it is running, and three more arrive while it stops.

Before this, `stop_on_signals` called threading.Event.set() in the handler: a second signal
nested in the first handler waited for the Event's lock for ever (5 hangs in 5 tries of `lvmd sim
--scenario workshop` with six SIGTERMs)."""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from lvmd.procs import free_port, stop_group

STOP_WITHIN_S = 2.0
#: A signal that reaches the process before Python has run lvmd's first line (the interpreter's
#: own start-up, tens of ms) ends it as any Python program: killed by the signal, nothing printed.
BEFORE_LVMD = (-signal.SIGTERM, -signal.SIGINT)


def _lvmd(*args: str, log: Path) -> subprocess.Popen:
    out = open(log, "w")  # noqa: SIM115 - the child owns it
    p = subprocess.Popen([sys.executable, "-m", "lvmd.cli", *args], stdout=out, stderr=subprocess.STDOUT,
                         text=True, start_new_session=True)
    out.close()
    return p


def _wait_for(log: Path, marker: str, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if marker in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"{marker!r} not in the output of {proc.args}:\n{log.read_text(errors='replace')}")


def _burst(proc: subprocess.Popen, rng: random.Random, n: int, first: int | None = None) -> list[int]:
    sent = []
    for k in range(n):
        sig = first if k == 0 and first is not None else rng.choice((signal.SIGTERM, signal.SIGINT))
        try:
            os.kill(proc.pid, sig)
        except ProcessLookupError:
            break
        sent.append(sig)
        time.sleep(rng.uniform(0.0, 0.03))
    return sent


def _signal_and_time(proc: subprocess.Popen, rng: random.Random, first: int | None = None) -> float:
    """Six signals, then three more while it stops; seconds from the first signal to the exit."""
    t0 = time.monotonic()
    _burst(proc, rng, 6, first)
    time.sleep(rng.uniform(0.05, 0.3))
    _burst(proc, rng, 3)
    try:
        proc.wait(STOP_WITHIN_S + 3.0)
    except subprocess.TimeoutExpired:
        stop_group(proc, 1.0)
        raise AssertionError(f"{proc.args} still running {STOP_WITHIN_S + 3.0} s after the signals") from None
    return time.monotonic() - t0


class Verbs:
    """How to start each verb (and what it needs running beside it), its 'running' line, its summary."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.helpers: list[subprocess.Popen] = []

    def _sim(self, scenario: str = "mscms1", *extra: str) -> tuple[Path, str]:
        ep = f"tcp/127.0.0.1:{free_port()}"
        site = self.tmp / "site.toml"
        log = self.tmp / "helper-sim.log"
        p = _lvmd("sim", "--scenario", scenario, "--site-out", str(site), "--dir", str(self.tmp / "dev"),
                  "--zenoh", ep, *extra, log=log)
        self.helpers.append(p)
        _wait_for(log, "lvmd sim: scenario", p)
        return site, ep

    def _router(self) -> str:
        ep = f"tcp/127.0.0.1:{free_port()}"
        log = self.tmp / "helper-router.log"
        p = _lvmd("router", "--listen", ep, log=log)
        self.helpers.append(p)
        _wait_for(log, "listening on", p)
        return ep

    def args(self, verb: str) -> tuple[list[str], str, str]:
        if verb == "router":
            return ["router", "--listen", f"tcp/127.0.0.1:{free_port()}"], "listening on", r"lvmd router: stopped"
        if verb == "watch":
            return ["watch", "--connect", self._router(), "--what", "obs"], "Ctrl-C stops", r"lvmd watch: \d+ obs"
        if verb == "view":
            return (["view", "--connect", self._router(), "--listen", f"127.0.0.1:{free_port()}"], "Ctrl-C stops",
                    r"lvmd view: stopped")
        if verb == "sim":
            ep = f"tcp/127.0.0.1:{free_port()}"
            return (["sim", "--scenario", "workshop", "--site-out", str(self.tmp / "s.toml"), "--dir",
                     str(self.tmp / "d"), "--zenoh", ep], "lvmd sim: scenario", r"lvmd sim: stopped; \{")
        if verb == "demo":
            return (["demo", "--scenario", "mscms1", "--no-view", "--zenoh", f"tcp/127.0.0.1:{free_port()}"],
                    "Probe tips", r"lvmd demo: stopped")
        if verb == "run":
            site, _ = self._sim()
            return ["run", "--site", str(site)], "Ctrl-C stops", r"lvmd run: stopped; \d+ observation"
        if verb == "record":
            site, _ = self._sim()
            return (["record", "--site", str(site), "--out", str(self.tmp / "rec")], "Ctrl-C stops",
                    r"lvmd record: done; events per device")
        if verb == "replay":
            return (["replay", str(self._recording()), "--pace", "recorded", "--listen",
                     f"tcp/127.0.0.1:{free_port()}"], "Ctrl-C stops", r"lvmd replay: (stopped; )?\d+ point")
        if verb == "calibrate":
            plan = self.tmp / "plan.toml"
            site, _ = self._sim("mscms1-cal", "--plan-out", str(plan))
            return (["calibrate", "--live", "--site", str(site), "--plan", str(plan), "--site-out",
                     str(self.tmp / "cal.toml")], "Ctrl-C ends", r"lvmd calibrate: ")
        raise KeyError(verb)

    def _recording(self) -> Path:
        site, _ = self._sim()
        rec = self.tmp / "rec"
        log = self.tmp / "helper-record.log"
        p = _lvmd("record", "--site", str(site), "--out", str(rec), "--duration", "3", log=log)
        assert p.wait(30) == 0, log.read_text()
        self.close()
        return rec

    def close(self) -> None:
        for p in self.helpers:
            stop_group(p, 3.0)
        self.helpers.clear()


VERB_NAMES = ["run", "sim", "demo", "view", "record", "replay", "calibrate", "router", "watch"]


@pytest.mark.parametrize("moment", ["start-up", "running"])
@pytest.mark.parametrize("verb", VERB_NAMES)
def test_a_burst_of_signals_stops_the_verb_with_its_summary(verb, moment, tmp_path):
    rng = random.Random(f"{verb}/{moment}")
    verbs = Verbs(tmp_path)
    try:
        args, running, summary = verbs.args(verb)
        log = tmp_path / f"{verb}.log"
        proc = _lvmd(*args, log=log)
        try:
            if moment == "start-up":
                # from the interpreter's start on; the first is a SIGTERM (systemd's, timeout's), so
                # that one reaching the interpreter before lvmd's first line ends it silently (a
                # SIGINT there is Python's own KeyboardInterrupt traceback, not lvmd's to catch)
                time.sleep(rng.uniform(0.1, 0.8))
                took = _signal_and_time(proc, rng, first=signal.SIGTERM)
            else:
                _wait_for(log, running, proc)
                time.sleep(rng.uniform(0.2, 1.0))
                took = _signal_and_time(proc, rng)
        finally:
            if proc.poll() is None:
                stop_group(proc, 1.0)
        out = log.read_text(errors="replace")
        print(f"{verb} {moment}: stopped {took:.2f} s after the first signal, exit status {proc.returncode}")
        assert took <= STOP_WITHIN_S, f"{verb} took {took:.2f} s to stop:\n{out}"
        if proc.returncode in BEFORE_LVMD and "lvmd" not in out:
            return
        assert "Traceback" not in out, out
        if moment == "running":
            # calibrate's status says whether the capture solved: 1 for stations missing (docs/calibration.md)
            assert proc.returncode in ((0, 1) if verb == "calibrate" else (0,)), out
            assert re.search(summary, out), f"no summary {summary!r}:\n{out}"
        elif proc.returncode in (0, 1):
            assert re.search(summary, out), f"no summary {summary!r}:\n{out}"
        else:  # stopped before the verb took signals over (its imports): 128 + the first signal
            assert proc.returncode in (128 + signal.SIGINT, 128 + signal.SIGTERM), out
    finally:
        verbs.close()


def test_signal_handler_takes_no_lock_so_a_nested_signal_cannot_hang():
    """In-process: the handler of lvmd.cli.signals while the main thread holds the stop event's
    lock (as inside Event.set()) returns at once, and the watcher sets the event afterwards."""
    from lvmd.cli import signals

    restore = signals.install()
    try:
        stop = signals.stop_event()
        with stop._cond:  # what a signal arriving inside Event.set() finds
            done = threading.Event()

            def nest():
                signals._handler(signal.SIGTERM, None)
                done.set()

            nest()
            assert done.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(2.0)
    finally:
        if restore is not None:
            restore()


#: A SIGTERM that arrives while lvmd installs its handlers (CI saw it: a demo stopping its simulator
#: as the simulator started its signal thread, and a KeyboardInterrupt traceback escaped).
EARLY = r"""
import os, signal, sys, threading
from lvmd.cli import entry
start = threading.Thread.start
def start_after_a_signal(self):
    if self.name == "signals":
        os.kill(os.getpid(), signal.SIGTERM)  # its Python handler runs inside install()
    start(self)
threading.Thread.start = start_after_a_signal
sys.argv = ["lvmd", "drivers"]
sys.exit(entry.main())
"""


#: A signal while lvmd imports its verbs (CI saw SIGTERM land inside numpy's import, which turned
#: the KeyboardInterrupt into "Importing the numpy C-extensions failed"): recorded, never raised
#: there, and lvmd exits with its status once the imports are done.
DURING_IMPORTS = r"""
import os, signal, sys
from lvmd.cli import signals
signals.install()
os.kill(os.getpid(), signal.SIGINT)
import numpy  # a C extension imported with the signal already handled
from lvmd.cli import entry
sys.argv = ["lvmd", "drivers"]
sys.exit(entry.main())
"""


@pytest.mark.parametrize(("script", "signum"), [(EARLY, signal.SIGTERM), (DURING_IMPORTS, signal.SIGINT)],
                         ids=["while-installing", "during-imports"])
def test_a_signal_before_the_verb_runs_is_an_exit_status_not_a_traceback(script, signum):
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert res.returncode == 128 + signum, res.stderr
    assert "Traceback" not in res.stderr and "scenarios" not in res.stdout, res.stderr
