"""The daemon: one supervised task per device, the fusion loop, status and liveliness.

Acquisition and fusion meet only on the bus: drivers publish observations, the fusion loop
subscribes to them like any other subscriber, so the two can run in one process or apart.
Nothing a device does can stop the daemon: a driver that raises is logged, reported on the diag
key and restarted after a back-off.
"""

from __future__ import annotations

import logging
import os
import re
import socket
import sys
import threading
import time
from collections.abc import Callable

from drivers.io import LiveIO
from lvmd import obsnode, service
from lvmd.batching import Flusher
from lvmd.bus import Bus
from lvmd.fusion_loop import STATUS_PERIOD_S, FusionLoop
from lvmd.heap import freeze_startup_objects
from lvmd.model import FusedPoint
from lvmd.recent import RecentObservations, keep_s_for
from lvmd.site import Site
from lvmd.siteload import check_devices
from lvmd.supervisor import DeviceSupervisor

log = logging.getLogger("lvmd.daemon")


def node_id() -> str:
    """`<host>-<pid>` with only the characters a zenoh key chunk may hold."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


#: A fusion loop that has not gone round for this long is stalled: the watchdog is not fed.
WATCHDOG_STALE_S = 5.0
#: The interpreter's thread switch interval in the daemon. At the default 5 ms a thread that
#: releases the GIL in a C call (every zenoh put, every socket read) waits up to 5 ms to get it
#: back while a busy thread computes: with ~20 driver threads the fusion loop then managed ≈ 330
#: observations/s at full workshop rates. 0.5 ms bounds that wait (measured in benchmarks/pipeline.py).
SWITCH_INTERVAL_S = 0.0005


class Daemon:
    """`lvmd run`: drivers and/or fusion for one site on one zenoh session."""

    def __init__(
        self,
        site: Site,
        role: str = "all",
        on_point: Callable[[FusedPoint], None] | None = None,
        bus: Bus | None = None,
        io_for: Callable[[str], LiveIO] | None = None,
        devices: set[str] | None = None,
        targets: set[str] | None = None,
    ) -> None:
        unknown = sorted((devices or set()) - set(site.devices))
        if unknown:
            raise ValueError(f"--devices: {', '.join(unknown)} not in {site.source}")
        self.site = site
        self.role = role
        acquire = role in ("all", "acquire")
        if acquire:
            check_devices(site)  # an unknown driver or a bad option is a SiteError, not a restart loop
        self.bus = bus or Bus(site.name, site.zenoh)
        self.recent = RecentObservations(keep_s_for(site.fusion.static_period_s)) if acquire else None
        #: publishes the devices' held observations at their age (lvmd.batching)
        self.flusher = None
        #: this node's key chunk on obsnode/<node> (host and process: unique among the site's nodes)
        self.node_id = node_id()
        if acquire and site.zenoh.obs_wire == "node":
            self.flusher = Flusher(self._put_node)
        elif acquire and site.zenoh.obs_wire != "json":
            self.flusher = Flusher()
        self.supervisors = (
            [
                DeviceSupervisor(d, site, self.bus, io_for(d.id) if io_for else None, self.recent, self.flusher)
                for d in site.devices.values()
                if not devices or d.id in devices
            ]
            if acquire
            else []
        )
        # alone with its devices a node has nobody to warm up from (its own buffer is empty)
        self.fusion = (
            FusionLoop(site, self.bus, on_point, targets=targets, warm_up=role == "fuse")
            if role in ("all", "fuse")
            else None
        )
        self._stop = threading.Event()
        self._queryables: list = []

    def _put_node(self, batches: list[bytes]) -> None:
        key = self.bus.keys.obsnode(self.node_id)
        for payload in obsnode.join(batches):
            self.bus.put(key, payload)

    def start(self) -> None:
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._queryables.append(self.bus.serve_config(self.site.to_json_dict()))
        if self.recent is not None:
            recent = self.recent
            self._queryables.append(self.bus.serve(self.bus.keys.obs("*"), lambda: recent.replies("/obs/")))
            self._queryables.append(self.bus.serve(self.bus.keys.obsbatch("*"), lambda: recent.replies("/obsbatch/")))
        if self.fusion is not None:
            self.fusion.start()
        for s in self.supervisors:
            s.start()
        threading.Thread(target=self._status_loop, name="status", daemon=True).start()
        freeze_startup_objects()  # full collections then walk what a running daemon makes, not its imports
        log.info(
            "site %s: %d device(s), fusion %s, zenoh %s listen=%s connect=%s",
            self.site.name,
            len(self.supervisors),
            "on" if self.fusion else "off",
            self.site.zenoh.mode,
            self.site.zenoh.listen,
            self.site.zenoh.connect,
            extra={"event": "started"},
        )
        service.notify(
            "READY=1",
            f"STATUS=site {self.site.name}: {len(self.supervisors)} device(s), fusion {'on' if self.fusion else 'off'}",
        )

    def healthy(self) -> bool:
        """What the systemd watchdog is told: the fusion loop (if any) went round in the last 5 s."""
        return self.fusion is None or time.monotonic() - self.fusion.heartbeat < WATCHDOG_STALE_S

    def _status_loop(self) -> None:
        watchdog = service.watchdog_interval_s()
        while not self._stop.wait(STATUS_PERIOD_S if watchdog is None else min(STATUS_PERIOD_S, watchdog)):
            for s in self.supervisors:
                try:
                    s.publish_status()
                except Exception:
                    log.debug("status publish failed", exc_info=True)
            if watchdog is not None:
                if self.fusion is None or self.healthy():
                    service.notify("WATCHDOG=1")
                else:
                    log.error(
                        "fusion loop stalled for %.0f s: not feeding the watchdog",
                        time.monotonic() - self.fusion.heartbeat,
                        extra={"event": "stalled"},
                    )

    def wait(self, duration_s: float | None = None) -> None:
        self._stop.wait(duration_s)

    def stop(self) -> None:
        service.notify("STOPPING=1")
        self._stop.set()
        for s in self.supervisors:
            s.stop()
        for s in self.supervisors:
            s.join(2.0)
            s.flush()
        if self.flusher is not None:
            self.flusher.stop()
        if self.fusion is not None:
            self.fusion.stop()
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:
                log.debug("undeclaring a queryable failed", exc_info=True)
        self.bus.close()
