"""`lvmd fuse`: lvm.obs/1 JSONL in, lvm.point/1 JSONL out (DESIGN.md §9), with the live loop's
epoch builder and engine. Points come out in input order (the order epochs were opened)."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import IO

from lvmd.errors import WireError
from lvmd.fusion.admission import refusal
from lvmd.fusion.core import FusionCore
from lvmd.fusion.engine import METHODS
from lvmd.model import MAX_SAMPLE_BYTES, FusedPoint, Observation, bounded_lines
from lvmd.site import Site

BATCH = 4096  # epochs fused per batched solve


def fuse_observations(
    site: Site,
    items: Iterable[tuple[int, Observation | str]],
    on_point: Callable[[FusedPoint], None],
    on_bad: Callable[[int, str], None],
    on_problem: Callable[[int, str], None],
    method: str = "cooperative",
    window_s: float | None = None,
) -> None:
    """The offline fusion of `lvmd fuse` and `lvmd replay`: `items` are (number, observation) or
    (number, why it is not one); epoch points come out in the order their epochs opened, tracked
    points (dynamic mode) as they are made, static averages when their period is complete."""
    if method not in METHODS:
        raise ValueError(f"--method {method}: expected one of {METHODS}")
    core = FusionCore(site, method, window_s)
    closed = []

    def emit(epochs) -> None:
        epochs.sort(key=lambda e: e.seq)
        for rep in core.fuse(epochs):
            for problem in rep.problems:
                on_problem(rep.epoch.t_first_ns, problem)
            for p in rep.points:
                on_point(p)

    for number, obs in items:
        if isinstance(obs, str):
            on_bad(number, obs)
            continue
        refused = refusal(site, obs)
        if refused is not None:
            (on_bad if refused.bad else on_problem)(number if refused.bad else obs.t_ns, refused.error)
            continue
        epochs, tracked = core.add(obs)
        for p in tracked:
            on_point(p)
        closed += epochs
        if len(closed) >= BATCH:
            # Keep input order: only epochs older than every still-open epoch may go out now.
            oldest_open = core.oldest_open_seq()
            ready = [e for e in closed if oldest_open is None or e.seq < oldest_open]
            closed = [e for e in closed if not (oldest_open is None or e.seq < oldest_open)]
            emit(ready)
    emit(closed + core.flush_epochs())
    for p in core.flush_modes():
        on_point(p)


def parsed_lines(src: IO[str]):
    """(line number, Observation or why the line is not one) of a JSONL stream; blank lines skipped."""
    for lineno, line in bounded_lines(src):
        if line is None:
            yield lineno, f"line longer than {MAX_SAMPLE_BYTES} bytes"
            continue
        if not line.strip():
            continue
        try:
            yield lineno, Observation.from_json(line)
        except WireError as e:
            yield lineno, str(e)


def fuse_stream(
    site: Site,
    src: IO[str],
    dst: IO[str],
    method: str = "cooperative",
    window_s: float | None = None,
    errors: IO[str] | None = None,
) -> int:
    """`lvmd fuse`: fuse a JSONL stream; returns the number of bad lines (each reported on `errors`
    with its number)."""
    bad = 0

    def on_bad(lineno: int, msg: str) -> None:
        nonlocal bad
        bad += 1
        if errors is not None:
            print(f"line {lineno}: {msg}", file=errors)

    def on_problem(t_ns: int, msg: str) -> None:
        if errors is not None:
            print(f"epoch at t_ns={t_ns}: {msg}", file=errors)

    def on_point(p: FusedPoint) -> None:
        dst.write(p.to_json() + "\n")

    fuse_observations(site, parsed_lines(src), on_point, on_bad, on_problem, method, window_s)
    return bad
