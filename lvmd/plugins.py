"""The plugin registry: drivers (`lvmd.drivers`) and simulators (`lvmd.sims`) are entry points,
listed once, in pyproject.toml (as python-can lists its interfaces).

An installed lvmd (pip, also `pip install -e .`) reads them from its package metadata, where a
third-party package can add its own. A source tree that was never installed has no metadata: the
same tables are then read from its pyproject.toml, so there is still one list.
"""

from __future__ import annotations

import tomllib
from functools import cache
from importlib import import_module
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

GROUPS = ("lvmd.drivers", "lvmd.sims")
PYPROJECT = Path(__file__).resolve().parent.parent / "pyproject.toml"


@cache
def _from_pyproject(group: str) -> dict[str, str]:
    try:
        doc = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError):
        return {}
    return dict(doc.get("project", {}).get("entry-points", {}).get(group, {}))


def registry(group: str) -> dict[str, str]:
    """name → "module:attribute" of every plugin registered under `group`."""
    if group not in GROUPS:
        raise ValueError(f"unknown plugin group {group!r}; expected one of {GROUPS}")
    found = {ep.name: ep.value for ep in entry_points(group=group)}
    return found or _from_pyproject(group)


def load(group: str, name: str) -> Any:
    """The class registered as `name` in `group`; KeyError naming the known ones if there is none."""
    table = registry(group)
    spec = table.get(name)
    if spec is None:
        kind = "driver" if group == "lvmd.drivers" else "simulator"
        raise KeyError(f"no {kind} named {name!r}; known: {', '.join(sorted(table))}")
    module, _, attr = spec.partition(":")
    return getattr(import_module(module), attr)
