"""TOML tables of site files and calibration plans: checked reads (every problem a SiteError naming
the file and the key, e.g. `site.toml: sensor[2] (id='us-1').sigma.d: must be >= 0`) and the
writer of such documents (`dump_site_toml`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lvmd.errors import SiteError


def get(table: dict, key: str, where: str, source: str, types: tuple, default: Any = ...) -> Any:
    """table[key] if it has one of `types` (a bool is not a number), else `default`; missing
    without a default, or of another type, is a SiteError naming `source` and `where.key`."""
    if key not in table:
        if default is ...:
            raise SiteError(source, f"{where}.{key}", "missing")
        return default
    v = table[key]
    if isinstance(v, bool) and bool not in types:
        raise SiteError(source, f"{where}.{key}", f"expected {names(types)}, got {v!r}")
    if not isinstance(v, types):
        raise SiteError(source, f"{where}.{key}", f"expected {names(types)}, got {v!r}")
    return v


def names(types: tuple) -> str:
    return " or ".join(t.__name__ for t in types)


def number(
    table: dict, key: str, where: str, source: str, default: Any = ..., positive: bool = False, nonneg: bool = False
) -> float:
    v = float(get(table, key, where, source, (int, float), default))
    if not math.isfinite(v):
        raise SiteError(source, f"{where}.{key}", "not finite")
    if positive and v <= 0:
        raise SiteError(source, f"{where}.{key}", f"must be > 0, got {v}")
    if nonneg and v < 0:
        raise SiteError(source, f"{where}.{key}", f"must be >= 0, got {v}")
    return v


def vec3(table: dict, key: str, where: str, source: str, default: Any = ...) -> np.ndarray:
    v = get(table, key, where, source, (list,), default)
    if len(v) != 3 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in v):
        raise SiteError(source, f"{where}.{key}", f"expected 3 numbers, got {v!r}")
    arr = np.array(v, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise SiteError(source, f"{where}.{key}", "not finite")
    return arr


def pose_cov(s: dict, kind: str, where: str, source: str) -> np.ndarray | None:
    """`pose_cov`: 6×6 (x, y, z, ω, φ, κ) or 3×3 for a distance sensor, symmetric, positive
    semi-definite (a free datum's covariance may be singular), SI units."""
    if "pose_cov" not in s:
        return None
    n = 3 if kind == "distance" else 6
    v = s["pose_cov"]
    ok = isinstance(v, list) and len(v) == n and all(isinstance(r, list) and len(r) == n for r in v)
    ok = ok and all(isinstance(a, (int, float)) and not isinstance(a, bool) for r in v for a in r)
    if not ok:
        raise SiteError(source, f"{where}.pose_cov", f"expected a {n}×{n} table of numbers for a {kind} sensor")
    m = np.array(v, dtype=float)
    scale = max(float(np.abs(m).max()), 1e-300)
    if not np.all(np.isfinite(m)) or np.abs(m - m.T).max() > 1e-9 * scale:
        raise SiteError(source, f"{where}.pose_cov", "not a finite symmetric matrix")
    if np.linalg.eigvalsh(m).min() < -1e-9 * scale:
        raise SiteError(source, f"{where}.pose_cov", "not positive semi-definite")
    return m


def str_list(table: dict, key: str, where: str, source: str, default: Any = ...) -> list[str]:
    v = get(table, key, where, source, (list,), default)
    if not all(isinstance(s, str) for s in v):
        raise SiteError(source, f"{where}.{key}", f"expected a list of strings, got {v!r}")
    return list(v)


def toml_key(k: str) -> str:
    """A key as TOML writes it: bare when it can be (A-Z a-z 0-9 _ -), else quoted (`"LHR-1:3"`)."""
    return k if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else _toml_value(str(k))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"cannot write non-finite {f} to TOML")
        return repr(f)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(a) for a in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{toml_key(k)} = {_toml_value(a)}" for k, a in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_site_toml(doc: dict[str, Any], header: str = "") -> str:
    """Write a site document as TOML with `[table]` and `[[array]]` headers, values inline.

    Small on purpose: site documents are tables of scalars, lists and inline tables."""
    out = [f"# {line}" for line in header.splitlines()]
    for key, val in doc.items():
        if isinstance(val, dict):
            out.append(f"\n[{key}]")
            out += [f"{toml_key(k)} = {_toml_value(v)}" for k, v in val.items()]
        elif isinstance(val, list) and val and all(isinstance(x, dict) for x in val):
            for item in val:
                out.append(f"\n[[{key}]]")
                out += [f"{toml_key(k)} = {_toml_value(v)}" for k, v in item.items()]
        else:
            out.insert(len(header.splitlines()), f"{key} = {_toml_value(val)}")
    return "\n".join(out) + "\n"
