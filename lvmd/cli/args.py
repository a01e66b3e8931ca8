"""Argument types and path checks shared by the verbs: one clear message for a bad value."""

from __future__ import annotations

import argparse
from pathlib import Path

from lvmd.errors import UsageError

Subparsers = argparse._SubParsersAction  # what `add_subparsers` returns; each verb adds its parser to it


def _number(text: str, kind: type, ok, expected: str):
    """An argparse value of `kind` (float or int) for which `ok(value)` holds, else a clear error."""
    try:
        v = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if not ok(v):
        raise argparse.ArgumentTypeError(f"{text!r}: expected {expected}")
    return v


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (durations, windows, waits)."""
    return _number(text, float, lambda v: 0 < v < float("inf"), "a number > 0")


def non_negative_float(text: str) -> float:
    """argparse type: a finite number ≥ 0."""
    return _number(text, float, lambda v: 0 <= v < float("inf"), "a number ≥ 0")


def positive_int(text: str) -> int:
    """argparse type: an integer ≥ 1 (repetitions, counts, processes)."""
    return _number(text, int, lambda v: v >= 1, "an integer ≥ 1")


def out_dir(path: str, flag: str) -> str:
    """A directory to write into, made if missing; a file in its place is a UsageError."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"{flag} {path}: exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"{flag} {path}: cannot create the directory: {e.strerror}") from None
    return path


def out_file(path: str, flag: str) -> str:
    """A file to write: its directory must exist and it must not be a directory."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{flag} {path}: is a directory")
    if not p.parent.is_dir():
        raise UsageError(f"{flag} {path}: directory {str(p.parent)!r} does not exist")
    return path


def in_file(path: str, flag: str) -> str:
    """A file to read: it must exist and be a regular file."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{flag} {path}: no such file")
    if p.is_dir():
        raise UsageError(f"{flag} {path}: is a directory, not a file")
    return path


def key_values(specs: list[str], flag: str) -> dict[str, str]:
    """`KEY=VALUE` arguments (repeatable flags) as a dict; anything else is a UsageError."""
    out = {}
    for s in specs:
        key, eq, value = s.partition("=")
        if not eq or not key.strip():
            raise UsageError(f"{flag} {s!r}: expected KEY=VALUE, e.g. scenario=mscms1")
        out[key.strip()] = value
    return out
