"""Driver options declared once, checked at site load (issue 16 §3, issue 15 item 5).

A driver class lists its `[[device]]` options as `Option`s (name, type, default, help, check), the
way libsurvive declares its config items. `resolve` turns a device table into the typed options
the driver reads, with defaults filled in; the site loader (`lvmd.siteload`) calls it for every
device before anything starts, so a wrong type, a missing `target` or a typo is a `SiteError`
naming the file and the key, never a driver thread that fails and restarts for ever.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

#: `Option.default` of an option that must be given.
REQUIRED: Any = type("Required", (), {"__repr__": lambda self: "required"})()
#: `Option.default` that stands for the device's own id (e.g. the `sensor` it measures as).
DEVICE_ID: Any = type("DeviceId", (), {"__repr__": lambda self: "the device id"})()
#: Keys of a device table that are the device's own, not options.
DEVICE_KEYS = ("id", "driver", "transport")


class OptionError(ValueError):
    """A bad option: `key` names it, the message says what is wrong."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")


@dataclass(frozen=True)
class Option:
    """One device option: `type` is float, int, bool, str or list (of strings)."""

    name: str
    type: type
    default: Any = REQUIRED
    help: str = ""
    #: Returns what is wrong with a value of the right type, or None.
    check: Callable[[Any], str | None] | None = None

    def coerce(self, value: Any) -> Any:
        t = self.type
        if t is bool:
            ok = isinstance(value, bool)
        elif t is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif t is float:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            value = float(value) if ok else value
        elif t is list:
            ok = isinstance(value, list) and all(isinstance(v, str) and v for v in value)
        else:
            ok = isinstance(value, str) and bool(value)
        if not ok:
            raise OptionError(self.name, f"expected {_TYPE_NAMES[t]}, got {value!r}")
        why = self.check(value) if self.check else None
        if why:
            raise OptionError(self.name, f"{why}, got {value!r}")
        return value

    def describe(self) -> str:
        default = (
            "required"
            if self.default is REQUIRED
            else "optional"
            if self.default is None
            else f"default {self.default!r}"
        )
        return f"{self.name} ({_TYPE_NAMES[self.type]}, {default}): {self.help}"


_TYPE_NAMES = {
    bool: "true or false",
    int: "an integer",
    float: "a finite number",
    str: "a non-empty string",
    list: "a list of non-empty strings",
}


def positive(v: float) -> str | None:
    return None if v > 0 else "must be > 0"


def in_range(lo: float, hi: float) -> Callable[[Any], str | None]:
    return lambda v: None if lo <= v <= hi else f"must be within {lo}…{hi}"


def one_of(*choices: str) -> Callable[[Any], str | None]:
    return lambda v: None if v in choices else f"must be one of {', '.join(map(repr, choices))}"


def non_empty(v: list) -> str | None:
    return None if v else "must name at least one"


def resolve(declared: tuple[Option, ...], table: Mapping[str, Any], device_id: str) -> dict[str, Any]:
    """The typed options of one device table: every declared option (its value or its default),
    unknown keys refused."""
    known = {o.name: o for o in declared}
    for key in table:
        if key not in known and key not in DEVICE_KEYS:
            names = ", ".join(sorted(known)) or "none"
            raise OptionError(key, f"unknown option for this driver (its options: {names})")
    out: dict[str, Any] = {}
    for o in declared:
        default = device_id if o.default is DEVICE_ID else o.default
        if o.name in table:
            out[o.name] = o.coerce(table[o.name])
        elif default is REQUIRED:
            raise OptionError(o.name, f"required ({o.help})" if o.help else "required")
        else:
            out[o.name] = default
    return out
