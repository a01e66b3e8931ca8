"""Run a Python program with a stall log: a thread that sleeps 1 ms at a time writes down each wake-up
more than `--late-ms` late (the process was descheduled, or a thread held the interpreter lock that
long), and `gc.callbacks` each garbage collection longer than `--gc-ms` and every full one. The
lines are `<time_ns> late <ms>` and `<time_ns> gc<generation> <ms>`; benchmarks/tail.py lines them
up with a run's latency stretches (`pipeline.py --stalls DIR` wraps every process in this).

    .venv/bin/python benchmarks/stallwatch.py OUT.log [--late-ms 15] [--gc-ms 2] -m lvmd.cli run ...
    .venv/bin/python benchmarks/stallwatch.py OUT.log path/to/script.py ARGS...
"""

from __future__ import annotations

import gc
import runpy
import sys
import threading
import time
from pathlib import Path


def watch(path: str, late_ms: float = 15.0, gc_ms: float = 2.0) -> None:
    """Start the watchdog thread and the collection callback, both writing to `path`."""
    out = open(path, "w", buffering=1)  # noqa: SIM115 (open for the life of the process)
    lock = threading.Lock()

    def write(kind: str, ms: float) -> None:
        with lock:
            out.write(f"{time.time_ns()} {kind} {ms:.1f}\n")

    def dog() -> None:
        last = time.monotonic_ns()
        while True:
            time.sleep(0.001)
            now = time.monotonic_ns()
            if now - last > late_ms * 1e6:
                write("late", (now - last) / 1e6)
            last = now

    started = [0]

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            started[0] = time.perf_counter_ns()
            return
        ms = (time.perf_counter_ns() - started[0]) / 1e6
        if ms > gc_ms or info["generation"] == 2:
            write(f"gc{info['generation']}", ms)

    threading.Thread(target=dog, name="stallwatch", daemon=True).start()
    gc.callbacks.append(on_gc)


def main() -> None:
    args = sys.argv[1:]
    if not args or args[0] in ("-h", "--help"):
        print(__doc__)
        raise SystemExit(0 if args else 2)
    path, args = args[0], args[1:]
    opts = {"--late-ms": 15.0, "--gc-ms": 2.0}
    while args and args[0] in opts:
        opts[args[0]] = float(args[1])
        args = args[2:]
    if not args:
        raise SystemExit("stallwatch: no program to run (-m MODULE ... or SCRIPT ...)")
    watch(path, opts["--late-ms"], opts["--gc-ms"])
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's lvmd, as `-m` from it
    if args[0] == "-m":
        sys.argv = [args[1], *args[2:]]
        runpy.run_module(args[1], run_name="__main__", alter_sys=True)
    else:
        sys.argv = args
        runpy.run_path(args[0], run_name="__main__")


if __name__ == "__main__":
    main()
