"""The view's door to the bus: the site's config (queried until a node answers), points (both
wires, lvmd.pointbatch.PointFeed), status, diagnostics, liveliness and the live calibration's
progress. Not the observations: at full rates their callbacks alone cost 5 % of a core
(benchmarks/view_load.py), and each device's status says how old its newest one is."""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from lvmd.bus import Keys
from lvmd.errors import SiteError, WireError
from lvmd.model import parse_json
from lvmd.site import MAX_SITE_BYTES
from lvmd.view.state import ViewState

log = logging.getLogger("lvmd.view")

CONFIG_RETRY_S = 2.0


def discover_site(bus, stop: threading.Event, say, deadline: float | None = None) -> str | None:
    """The one site answering `lvm/@v1/*/config` (the first by name if several do); None if stopped
    or past `deadline` (time.monotonic())."""
    said = False
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        names = sorted(
            {
                str(d["site"]["name"])
                for d in bus.get_json("lvm/@v1/*/config", timeout_s=2.0, max_bytes=MAX_SITE_BYTES)
                if isinstance(d, dict) and isinstance(d.get("site"), dict) and "name" in d["site"]
            }
        )
        if names:
            if len(names) > 1:
                log.warning("view: sites %s answer; showing %s (give --site NAME)", ", ".join(names), names[0])
            return names[0]
        if not said:
            say("no site has answered lvm/@v1/*/config yet; waiting (give --site NAME to choose one)")
            said = True
        stop.wait(CONFIG_RETRY_S)
    return None


class ViewFeeds:
    """Subscriptions of one site's keys into `state`; the config is fetched in a thread until found."""

    def __init__(self, bus, site: str, state: ViewState) -> None:
        from lvmd.pointbatch import PointFeed

        self.bus, self.keys, self.state = bus, Keys(site), state
        self._stop = threading.Event()
        k = self.keys
        self._subs: list[Any] = [
            PointFeed(bus, state.on_points, state.on_bad, keys=k),
            bus.subscribe(k.status("*"), self._status),
            bus.subscribe(k.diag("**"), self._diag),
            bus.subscribe(k.calibration, self._calibration),
            bus.watch_liveliness(state.on_alive, keys=k),
        ]
        self._config_thread = threading.Thread(target=self._config, name="view-config", daemon=True)
        self._config_thread.start()

    def _config(self) -> None:
        from lvmd.siteload import site_from_document

        said = False
        while not self._stop.is_set():
            docs = self.bus.get_json(self.keys.config, timeout_s=2.0, max_bytes=MAX_SITE_BYTES)
            if docs:
                try:
                    self.state.set_site(site_from_document(docs[0], f"bus:{self.keys.config}"))
                    log.info("view: site %s from %s", self.keys.site, self.keys.config)
                    return
                except SiteError as e:
                    self.state.set_waiting(f"the site config on {self.keys.config} is not valid: {e}")
                    log.error("view: %s", e)
            elif not said:
                self.state.set_waiting(f"waiting for {self.keys.config}: no node has answered yet (is `lvmd run` up?)")
                said = True
            self._stop.wait(CONFIG_RETRY_S)

    def _object(self, key: str, payload: bytes) -> dict[str, Any] | None:
        """The sample's JSON object (lvmd.model.parse_json: size-limited, no NaN); a refused one
        is counted and shown, as a refused point sample is."""
        try:
            obj = parse_json(payload)
        except WireError as e:
            self.state.on_bad(e.located(key))
            return None
        if not isinstance(obj, dict):
            self.state.on_bad(WireError("(root)", f"expected a JSON object, got {type(obj).__name__}", key))
            return None
        return obj

    def _status(self, key: str, payload: bytes) -> None:
        if (obj := self._object(key, payload)) is not None:
            self.state.on_status(obj)

    def _diag(self, key: str, payload: bytes) -> None:
        if (obj := self._object(key, payload)) is not None:
            self.state.on_diag(key.split("/diag/", 1)[-1], obj)

    def _calibration(self, key: str, payload: bytes) -> None:
        if (obj := self._object(key, payload)) is not None:
            self.state.on_calibration(obj)

    def close(self) -> None:
        self._stop.set()
        for s in self._subs:
            s.undeclare()
