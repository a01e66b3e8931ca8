"""lvm.obs/1 on `obs/<sensor>` for the subscribers that read zenoh alone (issue 34 item 1).

With `[zenoh] obs_wire = "auto"` (the default) an acquisition node publishes lvm.obsbatch/1
batches and, while any subscriber matches `obs/<sensor>` (zenoh's matching status), the
observations of that sensor also as lvm.obs/1 copies there (marked `lvmd.bus.COPY`): nothing
extra while nobody listens, every observation for a dashboard or a recorder that subscribes to
`lvm/@v1/<site>/obs/**` with any zenoh client.

lvmd's own readers (fusion, `lvmd view`, `lvmd watch`, `lvmd calibrate --live`) read the
batches, and must not make the nodes publish copies: they hold a subscription on `obs/*` only
while some publisher says its observations travel as lvm.obs/1 alone, with a liveliness token on
`obsjson/<name>` (lvmd nodes with `obs_wire = "json"`, `lvmd replay`, any other program that
publishes observations for lvmd to fuse: docs/wire-format.md), or when told to always (a site
with no `[[device]]` is fed from outside).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

log = logging.getLogger("lvmd.bus")


class Matching:
    """Whether any subscriber matches one publisher's key, kept up to date by zenoh's matching
    listener (read as a plain attribute: no lock, no call per observation)."""

    def __init__(self, publisher: Any) -> None:
        self.on = False
        self._listener = publisher.declare_matching_listener(self._changed)
        self.on = bool(publisher.matching_status.matching)

    def _changed(self, status: Any) -> None:
        self.on = bool(status.matching)

    def undeclare(self) -> None:
        try:
            self._listener.undeclare()
        except Exception:  # the session may be closed already
            log.debug("undeclaring a matching listener failed", exc_info=True)


class PlainCopies:
    """The publisher side: per sensor, whether its lvm.obs/1 copies have a subscriber."""

    def __init__(self, bus: Any) -> None:
        self.bus = bus
        self._by_sensor: dict[str, Matching] = {}

    def wanted(self, sensor: str) -> bool:
        m = self._by_sensor.get(sensor)
        if m is None:
            m = self._by_sensor[sensor] = self.bus.matching(self.bus.keys.obs(sensor))
        return m.on

    def close(self) -> None:
        for m in self._by_sensor.values():
            m.undeclare()
        self._by_sensor.clear()


class PlainReader:
    """The reader side: `callback(key, payload)` for lvm.obs/1 samples on `obs/*` (copies skipped),
    subscribed only while a token on `obsjson/*` is alive, or always with `always=True`."""

    def __init__(self, bus: Any, callback: Callable[[str, bytes], None], always: bool = False) -> None:
        self.bus = bus
        self.callback = callback
        self._lock = threading.Lock()
        self._announced: set[str] = set()
        self._sub: Any = None
        self._closed = False
        self._copies_before = 0  # copies skipped by subscriptions since undeclared
        self._liveliness = None
        if always:
            self._open()
        else:
            self._liveliness = bus.watch_liveliness(self._token, key=bus.keys.obsjson("*"))

    @property
    def subscribed(self) -> bool:
        return self._sub is not None

    @property
    def copies_skipped(self) -> int:
        sub = self._sub
        return self._copies_before + (sub.copies_skipped if sub is not None else 0)

    def _open(self) -> None:
        self._sub = self.bus.subscribe(self.bus.keys.obs("*"), self.callback, skip_copies=True)

    def _token(self, name: str, alive: bool) -> None:
        with self._lock:
            if self._closed:
                return
            (self._announced.add if alive else self._announced.discard)(name)
            if self._announced and self._sub is None:
                log.info("lvm.obs/1 publisher %s: reading obs/*", name)
                self._open()
            elif not self._announced and self._sub is not None:
                log.info("no lvm.obs/1 publisher left: not reading obs/*")
                self._copies_before += self._sub.copies_skipped
                self._sub.undeclare()
                self._sub = None

    def undeclare(self) -> None:
        with self._lock:
            self._closed = True
            for handle in (self._liveliness, self._sub):
                if handle is not None:
                    try:
                        handle.undeclare()
                    except Exception:
                        log.debug("undeclaring failed", exc_info=True)
            self._sub = self._liveliness = None
