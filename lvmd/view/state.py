"""Everything the page shows, kept by `lvmd view` from the bus (lvmd.view.feeds): the newest point
per target, trails, device rows, a diagnostics feed, the live calibration's progress.

Decimation (issue 14 item 4): a point that arrives costs one dict store; the page's summary is
made per target at most once per frame (`frame()`, a few tens a second), whatever the bus's rate.
A rejected or degraded point is never lost to it: each is counted, and the feed gets one line per
target, verdict and second with the count and the newest one's failed checks."""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from lvmd.site import Site
from lvmd.view.scene import point_summary, scene_of

#: a device whose newest status is older than this is stale (status comes every second)
STATUS_STALE_S = 3.0
#: a connected device that has sent observations before and none for this long is stale
DATA_STALE_S = 2.0
#: trail: one position per target every TRAIL_PERIOD_S, the newest TRAIL_LEN kept
TRAIL_PERIOD_S, TRAIL_LEN = 0.1, 300
DIAG_LEN = 200
#: device rows go out with a frame this often, and at once when a state changes
DEVICES_PERIOD_S = 0.5
#: diag events shown in the feed (others are counted): what an operator acts on
SHOWN_DIAG = {
    "connected": "info",
    "disconnected": "error",
    "open_failed": "error",
    "driver_error": "error",
    "bad_line": "warn",
    "seq_gap": "warn",
    "seq_reset": "warn",
    "clock_jump": "warn",
    "clock_stall": "warn",
    "clock_resumed": "info",
    "unusable_observation": "warn",
    "fusion_error": "error",
    "not_fused": "warn",
    "late_observations": "warn",
    "overload": "warn",
    "shed": "warn",
    "quarantine": "warn",
    "quarantine_lifted": "info",
    "unplugged": "warn",
    "replugged": "info",
    "timeout": "warn",
    "rejected_input": "warn",
}


class ViewState:
    """Thread-safe: zenoh's threads call the `on_*` methods, the server `snapshot()` and `frame()`."""

    def __init__(self, site_name: str | None = None, clock: Callable[[], float] = time.time) -> None:
        self._lock = threading.Lock()
        self.clock = clock
        self.site_name = site_name
        self.scene: dict[str, Any] | None = None
        self._scene_dirty = False
        self.waiting = "waiting for the site's config on the bus (no node has answered yet)"
        self.devices: dict[str, dict[str, Any]] = {}
        self._newest: dict[str, dict[str, Any]] = {}  # raw lvm.point/1 dicts, newest per target
        self._dirty: set[str] = set()
        self.points: dict[str, dict[str, Any]] = {}  # summaries, as last sent
        self.trails: dict[str, deque] = {}
        self._trail_t: dict[str, float] = {}
        # (target, verdict) → [count since its last line, the newest such point, t of that line]
        self._rejected: dict[tuple[str, str], list[Any]] = {}
        self.diag: deque = deque(maxlen=DIAG_LEN)
        self._new_diag: list[dict[str, Any]] = []
        self._diag_n = 0  # each line numbered: a page that has it from a snapshot skips it in a frame
        self._unsent: set[str] = set()  # summarised (by a frame or a snapshot), not yet in a frame
        self._trail_unsent: set[str] = set()
        self.calib: dict[str, Any] | None = None
        self._calib_dirty = False
        self.feeds: dict[str, float] = {}  # feed → time of its newest sample
        names = ("points", "rejected", "degraded", "point_samples", "bad_samples", "status", "diag")
        self.counters = dict.fromkeys(names, 0)
        self.seq = 0
        self._devices_sent = 0.0
        self._device_states: dict[str, str] = {}

    # -- intake (zenoh threads) ---------------------------------------------------------------
    def set_site(self, site: Site) -> None:
        scene = scene_of(site)
        with self._lock:
            self.site_name = site.name
            self.scene = scene
            self._scene_dirty = True  # the next frame carries it: a page may have come first
            self.waiting = ""
            for d in site.devices.values():
                row = self.devices.setdefault(d.id, _empty_row(d.id))
                row.update(driver=d.driver, transport=d.transport, in_site=True)
            self.feeds["config"] = self.clock()

    def set_waiting(self, why: str) -> None:
        with self._lock:
            self.waiting = why

    def on_points(self, points: list[dict[str, Any]]) -> None:
        now = self.clock()
        with self._lock:
            self.counters["point_samples"] += 1
            self.feeds["points"] = now
            for p in points:
                target = p.get("target")
                if not isinstance(target, str):
                    continue
                self.counters["points"] += 1
                self._newest[target] = p
                self._dirty.add(target)
                verdict = p.get("verdict")
                if verdict in ("rejected", "degraded"):
                    self.counters[verdict] += 1
                    r = self._rejected.setdefault((target, verdict), [0, None, 0.0])
                    r[0] += 1
                    r[1] = p

    def on_bad(self, error: Exception) -> None:
        with self._lock:
            self.counters["bad_samples"] += 1
            self._add_diag("warn", "bus", f"refused sample: {error}")

    def on_status(self, status: dict[str, Any]) -> None:
        now = self.clock()
        dev = status.get("device")
        if not isinstance(dev, str):
            return
        with self._lock:
            self.counters["status"] += 1
            self.feeds["status"] = now
            row = self.devices.setdefault(dev, _empty_row(dev))
            row["status_at"] = now
            age = status.get("last_obs_age_s")
            if isinstance(age, int | float) and age >= 0:
                row["data_at"] = now - age
                self.feeds["obs"] = max(self.feeds.get("obs", -1e300), now - age)
            for k in ("driver", "transport", "connected", "since_ns", "reason", "rate_hz", "clock", "role", "queue"):
                if k in status:
                    row[k] = status[k]

    def on_alive(self, device: str, alive: bool) -> None:
        with self._lock:
            row = self.devices.setdefault(device, _empty_row(device))
            row["alive"] = alive
            if not alive:
                row["connected"] = False

    def on_diag(self, scope: str, event: dict[str, Any]) -> None:
        name = str(event.get("event", "?"))
        with self._lock:
            self.counters["diag"] += 1
            self.feeds["diag"] = self.clock()
            if scope.startswith("device/"):
                row = self.devices.get(scope[len("device/") :])
                if row is not None and name == "disconnected":
                    row["connected"] = False  # at once, not at the next status
            level = SHOWN_DIAG.get(name)
            if level is None:
                return
            fields = {k: v for k, v in event.items() if k not in ("event", "site") and _small(v)}
            text = name + (": " + ", ".join(f"{k}={_fmt(v)}" for k, v in fields.items()) if fields else "")
            self._add_diag(level, scope, text)

    def on_calibration(self, progress: dict[str, Any]) -> None:
        with self._lock:
            self.calib = progress
            self._calib_dirty = True
            self.feeds["calibration"] = self.clock()

    # -- output (server thread) -----------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """The whole view: what a page that just connected draws first (/api/state, and the first
        event of /events)."""
        now = self.clock()
        with self._lock:
            self._summarise(now)
            return {
                "type": "state",
                "t": now,
                "site": self.site_name,
                "waiting": self.waiting,
                "scene": self.scene,
                "points": dict(self.points),
                "trails": {t: list(v) for t, v in self.trails.items()},
                "devices": self._device_rows(now),
                "diag": list(self.diag),
                "calibration": self.calib,
                "feeds": self._feed_ages(now),
                "counters": dict(self.counters),
                "seq": self.seq,
            }

    def frame(self) -> dict[str, Any]:
        """What changed since the previous frame: summaries of the targets that got points, trail
        positions, new diagnostics, device rows (every DEVICES_PERIOD_S or on a change)."""
        now = self.clock()
        with self._lock:
            self.seq += 1
            self._summarise(now)
            changed, self._unsent = sorted(self._unsent), set()
            trail, self._trail_unsent = sorted(self._trail_unsent), set()
            out: dict[str, Any] = {
                "type": "frame",
                "t": now,
                "seq": self.seq,
                "points": {t: self.points[t] for t in changed},
                "trail": {t: self.trails[t][-1] for t in trail},
                "feeds": self._feed_ages(now),
                "counters": dict(self.counters),
                "waiting": self.waiting,
            }
            rows = self._device_rows(now)
            states = {r["id"]: r["state"] for r in rows}
            if states != self._device_states or now - self._devices_sent >= DEVICES_PERIOD_S:
                out["devices"] = rows
                self._device_states, self._devices_sent = states, now
            if self._new_diag:
                out["diag"], self._new_diag = self._new_diag, []
            if self._scene_dirty:
                out["scene"], out["site"], self._scene_dirty = self.scene, self.site_name, False
            if self._calib_dirty:
                out["calibration"], self._calib_dirty = self.calib, False
            return out

    # -- helpers (lock held) -------------------------------------------------------------------
    def _summarise(self, now: float) -> None:
        """Summaries of the targets that got points since, for the next frame (a snapshot made in
        between does not take them from the other pages' frames)."""
        changed = sorted(self._dirty)
        self._unsent.update(changed)
        for t in changed:
            s = point_summary(self._newest[t])
            self.points[t] = s
            if s["x"] is not None and now - self._trail_t.get(t, -1e9) >= TRAIL_PERIOD_S:
                self.trails.setdefault(t, deque(maxlen=TRAIL_LEN)).append([*s["x"], s["t_ns"]])
                self._trail_t[t] = now
                self._trail_unsent.add(t)
        self._dirty.clear()
        for (t, verdict), r in self._rejected.items():
            if r[0] and now - r[2] >= 1.0:
                failed = point_summary(r[1])["failed"]
                why = "; ".join(_check_text(c) for c in failed if not c["warning"]) or "no deciding check named"
                if verdict == "degraded":  # exclude-and-resolve: what was left out
                    why = f"excluded {r[1].get('excluded')}; {why}"
                level = "error" if verdict == "rejected" else "warn"
                self._add_diag(level, f"point/{t}", f"{r[0]} {verdict} epoch(s); newest: {why}")
                r[0], r[2] = 0, now

    def _add_diag(self, level: str, scope: str, text: str) -> None:
        self._diag_n += 1
        entry = {"n": self._diag_n, "t": self.clock(), "level": level, "scope": scope, "text": text}
        self.diag.append(entry)
        self._new_diag.append(entry)

    def _device_rows(self, now: float) -> list[dict[str, Any]]:
        rows = []
        for dev in sorted(self.devices):
            row = dict(self.devices[dev])
            row["state"] = device_state(row, now)
            row["status_age_s"] = None if row.get("status_at") is None else now - row["status_at"]
            row["data_age_s"] = None if row.get("data_at") is None else now - row["data_at"]
            rows.append(row)
        return rows

    def _feed_ages(self, now: float) -> dict[str, float]:
        return {k: now - t for k, t in self.feeds.items()}


def device_state(row: dict[str, Any], now: float) -> str:
    """connected, stale (no status for STATUS_STALE_S, or no observation for DATA_STALE_S from a
    device that sent some), lost (it said it is disconnected, or its liveliness token went), or
    unknown (in the site, never heard of)."""
    if row.get("status_at") is None and row.get("alive") is None:
        return "unknown"
    if row.get("connected") is False or row.get("alive") is False:
        return "lost"
    if row.get("status_at") is not None and now - row["status_at"] > STATUS_STALE_S:
        return "stale"
    if row.get("data_at") is not None and now - row["data_at"] > DATA_STALE_S:
        return "stale"
    return "connected"


def _empty_row(dev: str) -> dict[str, Any]:
    return {
        "id": dev,
        "driver": None,
        "transport": None,
        "connected": None,
        "since_ns": None,
        "reason": None,
        "rate_hz": None,
        "clock": None,
        "status_at": None,
        "data_at": None,
        "alive": None,
        "in_site": False,
    }


def _check_text(c: dict[str, Any]) -> str:
    stat, thr = c.get("statistic"), c.get("threshold")
    if isinstance(stat, int | float) and isinstance(thr, int | float):
        return f"{c['name']} {stat:.3g} (threshold {thr:.3g})"
    return str(c.get("name"))


def _small(v: Any) -> bool:
    return isinstance(v, str | int | float | bool) or v is None


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)
