"""A raw object's leaves: how lvm.obsbatch/1 flattens an observation's `raw` into columns (a path
of keys per leaf, e.g. ["emscon", "dVal1"]) and rebuilds it (lvmd.obsbatch)."""

from __future__ import annotations

from typing import Any


def raw_leaves(raw: dict, prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    """(path, value) of every leaf of a raw object, depth first in key order; an empty object is a
    leaf (it has nothing to flatten)."""
    out: list[tuple[tuple[str, ...], Any]] = []
    for k, v in raw.items():
        if isinstance(v, dict) and v and all(isinstance(x, str) for x in v):
            out += raw_leaves(v, (*prefix, k))
        else:
            out.append(((*prefix, k), v))
    return out


def nest_leaves(paths: list[tuple[str, ...]], values: list[Any]) -> dict[str, Any]:
    """The raw object of a row from its leaves (the inverse of `raw_leaves`)."""
    d: dict[str, Any] = {}
    for path, v in zip(paths, values, strict=True):
        node = d
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = v
    return d
