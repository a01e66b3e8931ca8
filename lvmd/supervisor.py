"""One device's driver in a supervised thread: the driver's `DeviceLink` (stamps, sequence numbers,
publishing on the bus), status and liveliness, and a restart with back-off when the driver raises."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from drivers import driver_class
from drivers.io import LiveIO
from lvmd.batching import DeviceBatcher, Flusher
from lvmd.bus import COPY, Bus
from lvmd.clocks import DeviceTime
from lvmd.model import Observation
from lvmd.plainobs import PlainCopies
from lvmd.recent import RecentObservations
from lvmd.sequence import SeqStamper
from lvmd.site import DeviceConfig, Site

log = logging.getLogger("lvmd.daemon")

RESTART_BACKOFF_S = (0.5, 1.0, 2.0, 5.0)


class DeviceSupervisor:
    """Runs one driver in a thread; implements the driver's `DeviceLink`."""

    def __init__(
        self,
        device: DeviceConfig,
        site: Site,
        bus: Bus,
        io: LiveIO | None = None,
        recent: RecentObservations | None = None,
        flusher: Flusher | None = None,
    ) -> None:
        self.device = device
        #: The node's recent observations, for a fusion node that joins late (lvmd.recent).
        self.recent = recent
        #: The driver's transports and clock (drivers.io); a RecordingIO for `lvmd record`.
        self.io = io or LiveIO()
        self.time = DeviceTime(driver_class(device.driver), device.id)
        #: Called with every observation after it is stamped (the recorder keeps them).
        self.on_observation: Callable[[Observation], None] | None = None
        self.site = site
        self.bus = bus
        self.counters: Counter[str] = Counter()
        self.up = False
        self.since_ns = time.time_ns()
        self.last_reason = ""
        self._token = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name=f"dev-{device.id}", daemon=True)
        self._obs_window: list[float] = []
        self.seq = SeqStamper()
        #: lvm.obsbatch/1 and/or lvm.obs/1 JSON (`[zenoh] obs_wire`, lvmd.batching)
        wire = site.zenoh.obs_wire
        self.json = wire in ("json", "both")
        #: obs_wire "auto" (and "node"): lvm.obs/1 copies of the sensors a subscriber matches (lvmd.plainobs)
        self.plain = PlainCopies(bus) if wire in ("auto", "node") else None
        #: obs_wire "json": the token that tells lvmd's readers to read obs/* (lvmd.plainobs)
        self._json_token = None
        self.batcher = DeviceBatcher(device.id, self._publish_batch, flusher or Flusher()) if wire != "json" else None
        #: where a batch goes: its own sample, or the node's next one (obs_wire "node", lvmd.batching)
        self._send_batch: Callable[[bytes], None] = (
            self.batcher.flusher.collect
            if self.batcher is not None and self.batcher.flusher.node
            else lambda payload: self.bus.put(self.bus.keys.obsbatch(self.device.id), payload)
        )

    # --- DeviceLink ---------------------------------------------------------------------------
    def observation(self, obs: Observation) -> None:
        self._clock_events(self.time.observation(obs))
        self.seq.stamp(obs)
        self.counters["observations"] += 1
        if self.on_observation is not None:
            self.on_observation(obs)
        self._obs_window.append(time.monotonic())
        if self.batcher is not None:
            self.batcher.add(obs)  # with obs_wire "both", the JSON copies follow their batch
        else:
            self._publish_json(obs, self.recent)

    def _publish_json(self, obs: Observation, recent: RecentObservations | None, copy: bool = False) -> None:
        key, payload = self.bus.keys.obs(obs.sensor), obs.to_json()
        self.bus.put(key, payload, COPY if copy else None)
        if recent is not None:
            recent.add(key, obs.t_ns, payload)

    def _publish_batch(self, payload: bytes, held: list[Observation]) -> None:
        """A batch, then (obs_wire "both") its observations as lvm.obs/1 marked COPY, which fusion
        nodes skip (they have them from the batch)."""
        self._send_batch(payload)
        self.counters["batches"] += 1
        self.counters["batch_bytes"] += len(payload)
        if self.recent is not None:
            self.recent.add(self.bus.keys.obsbatch(self.device.id), max(o.t_ns for o in held), payload)
        if self.json:
            for o in held:
                self._publish_json(o, None, copy=True)
        elif self.plain is not None:
            wanted = self.plain.wanted
            for o in held:
                if wanted(o.sensor):
                    self._publish_json(o, None, copy=True)
                    self.counters["plain_copies"] += 1

    def flush(self) -> None:
        """Publish the observations still held for a batch (at stop)."""
        if self.batcher is not None:
            self.batcher.flush()
        if self.plain is not None:
            self.plain.close()

    def clock_sample(self, t_device: float, t_host_ns: int) -> None:
        self._clock_events(self.time.sample(t_device, t_host_ns))

    def _clock_events(self, events: list[str]) -> None:
        for ev in events:
            why = self.time.why(ev)
            log.warning("device %s: %s", self.device.id, why, extra={"device": self.device.id, "event": f"clock_{ev}"})
            self.diag(f"clock_{ev}", error=why, clock=self.time.state())

    def diag(self, event: str, **fields: Any) -> None:
        self.counters[f"diag:{event}"] += 1
        self.bus.diag(f"device/{self.device.id}", event, t_ns=time.time_ns(), **fields)

    def count(self, counter: str, n: int = 1) -> None:
        self.counters[counter] += n

    def connected(self, up: bool, reason: str = "") -> None:
        with self._lock:
            if up == self.up:
                return
            self.up, self.since_ns, self.last_reason = up, time.time_ns(), reason
            if up:
                self._token = self.bus.alive_token(self.device.id)
                log.info(
                    "device %s connected on %s",
                    self.device.id,
                    self.device.transport,
                    extra={"device": self.device.id, "event": "connected"},
                )
            else:
                if self._token is not None:
                    self._token.undeclare()
                    self._token = None
                (log.info if reason == "stopped" else log.warning)(
                    "device %s disconnected: %s",
                    self.device.id,
                    reason,
                    extra={"device": self.device.id, "event": "disconnected"},
                )
        self.diag("connected" if up else "disconnected", reason=reason, transport=self.device.transport)
        self.publish_status()

    # --- supervision --------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        now = time.monotonic()
        self._obs_window = [t for t in self._obs_window if now - t < 5.0]
        return {
            "device": self.device.id,
            "driver": self.device.driver,
            "transport": self.device.transport,
            "connected": self.up,
            "since_ns": self.since_ns,
            "reason": self.last_reason,
            "rate_hz": round(len(self._obs_window) / 5.0, 2),
            # how long ago its newest observation was made (s; None: none in 5 s): a reader sees a
            # device that went quiet without subscribing to its observations (lvmd view)
            "last_obs_age_s": round(now - self._obs_window[-1], 4) if self._obs_window else None,
            "counters": dict(self.counters),
            "clock": self.time.state(),
            "t_ns": time.time_ns(),
        }

    def publish_status(self) -> None:
        self.bus.put_json(self.bus.keys.status(self.device.id), self.status())

    def start(self) -> None:
        if self.json and self.batcher is None:
            self._json_token = self.bus.announce_plain(self.device.id)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)
        for token in (self._token, self._json_token):
            if token is not None:
                token.undeclare()
        self._token = self._json_token = None

    def _main(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                driver = driver_class(self.device.driver)(self.device, self.site, self)
                driver.run(self._stop)
                return
            except Exception as e:  # a driver bug must not take the daemon down
                failures += 1
                delay = RESTART_BACKOFF_S[min(failures - 1, len(RESTART_BACKOFF_S) - 1)]
                log.exception(
                    "driver %s of device %s failed; restarting in %.1f s",
                    self.device.driver,
                    self.device.id,
                    delay,
                    extra={"device": self.device.id, "event": "driver_error"},
                )
                self.connected(False, f"driver error: {e}")
                self.diag("driver_error", error=repr(e), restart_in_s=delay)
                self._stop.wait(delay)
