"""The daemon: one supervised task per device, the fusion loop, status and liveliness.

Acquisition and fusion meet only on the bus: drivers publish observations, the fusion loop
subscribes to them like any other subscriber, so the two can run in one process or apart.
Nothing a device does can stop the daemon: a driver that raises is logged, reported on the diag
key and restarted after a back-off.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from drivers import driver_class
from drivers.io import LiveIO
from lvmd import service
from lvmd.bus import Bus
from lvmd.clocks import DeviceTime
from lvmd.errors import WireError
from lvmd.fusion.core import FusionCore
from lvmd.fusion.engine import SUPPORTED_KINDS
from lvmd.intake import DiagAggregator, Shedder
from lvmd.model import FusedPoint, Observation
from lvmd.recent import RecentObservations, keep_s_for
from lvmd.sequence import GapTracker, SeqStamper, stream_of
from lvmd.site import DeviceConfig, Site
from lvmd.siteload import check_devices

log = logging.getLogger("lvmd.daemon")

STATUS_PERIOD_S = 1.0
RESTART_BACKOFF_S = (0.5, 1.0, 2.0, 5.0)
#: Extra wait after an epoch's window before it is fused, for observations still in flight (a
#: rotary-laser revolution is reported after it ends; a loaded host delays some drivers).
EPOCH_GRACE_S = 0.25
NOT_FUSED_PERIOD_S = 5.0
#: How long a starting fusion node waits for the acquisition nodes' recent observations.
WARM_UP_TIMEOUT_S = 1.0
#: A fusion loop that has not gone round for this long is stalled: the watchdog is not fed.
WATCHDOG_STALE_S = 5.0
#: Observations taken off the queue per fusion step.
MAX_BATCH = 2000
#: How often the fusion loop publishes its aggregated input reports (lvmd.intake).
REPORT_FLUSH_S = 0.05
#: The interpreter's thread switch interval in the daemon. At the default 5 ms a thread that
#: releases the GIL in a C call (every zenoh put, every socket read) waits up to 5 ms to get it
#: back while a busy thread computes: with ~20 driver threads the fusion loop then managed ≈ 330
#: observations/s at full workshop rates. 0.5 ms bounds that wait (measured in benchmarks/pipeline.py).
SWITCH_INTERVAL_S = 0.0005


class DeviceSupervisor:
    """Runs one driver in a thread; implements the driver's `DeviceLink`."""

    def __init__(
        self,
        device: DeviceConfig,
        site: Site,
        bus: Bus,
        io: LiveIO | None = None,
        recent: RecentObservations | None = None,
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

    # --- DeviceLink ---------------------------------------------------------------------------
    def observation(self, obs: Observation) -> None:
        self._clock_events(self.time.observation(obs))
        self.seq.stamp(obs)
        self.counters["observations"] += 1
        if self.on_observation is not None:
            self.on_observation(obs)
        self._obs_window.append(time.monotonic())
        key, payload = self.bus.keys.obs(obs.sensor), obs.to_json()
        self.bus.put(key, payload)
        if self.recent is not None:
            self.recent.add(key, obs.t_ns, payload)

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
            "counters": dict(self.counters),
            "clock": self.time.state(),
            "t_ns": time.time_ns(),
        }

    def publish_status(self) -> None:
        self.bus.put_json(self.bus.keys.status(self.device.id), self.status())

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)
        if self._token is not None:
            self._token.undeclare()
            self._token = None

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


class FusionLoop:
    """Subscribes to every observation of the site, builds epochs, fuses and publishes points."""

    def __init__(
        self,
        site: Site,
        bus: Bus,
        on_point: Callable[[FusedPoint], None] | None = None,
        now_ns: Callable[[], int] = time.time_ns,
        targets: set[str] | None = None,
        warm_up: bool = True,
    ) -> None:
        self.site = site
        self.bus = bus
        #: This node's partition of the targets (None: all); a probe's targets go together.
        self.targets = None
        if targets:
            self.targets = set(targets)
            for t in list(targets):
                pr = site.probe_of(t) or next((q for q in site.probes.values() if q.tip == t), None)
                if pr is not None:
                    self.targets |= set(pr.targets)
        #: The site time now (a replay at the recorded pace runs on the recording's time).
        self.now_ns = now_ns
        self.on_point = on_point
        self.core = FusionCore(site)
        self.counters: Counter[str] = Counter()
        #: Sequence gaps per sensor on the bus (lvmd.sequence): lost observations are reported.
        self.gaps = GapTracker(self._gap_report)
        #: Seconds spent per activity (in the status sample): where a loaded loop's time goes.
        self.busy: Counter[str] = Counter()
        self._not_fused: dict[str, float] = {}
        self._late_said = 0.0
        self._q: queue.Queue[bytes | None] = queue.Queue(maxsize=100_000)
        #: Rejected input is reported aggregated (first sample of each key and second, then a count),
        #: and bad samples are shed in the receive thread (lvmd.intake).
        self.reports = DiagAggregator(lambda event, fields: self.bus.diag("fusion", event, **fields))
        self.shedder = Shedder(self.reports)
        self._next_flush = 0.0
        self._sub = None
        self._point_q = None
        #: The newest point of each target (answered on a query of point/*: a late subscriber's state).
        self.latest: dict[str, str] = {}
        #: (sensor, seq, t_ns) of the observations the warm-up took from the acquisition nodes'
        #: recent buffers: the same ones arriving live meanwhile are not fused twice.
        self._warm: set[tuple[str, int, int]] = set()
        #: Query the acquisition nodes' recent observations at start (lvmd.recent).
        self.warm_up = warm_up
        self._thread = threading.Thread(target=self._main, name="fusion", daemon=True)
        self._stop = threading.Event()
        #: monotonic time the loop last went round (the systemd watchdog's health check)
        self.heartbeat = time.monotonic()

    def start(self) -> None:
        self._sub = self.bus.subscribe(self.bus.keys.obs("*"), self._on_sample)
        self._point_q = self.bus.serve(self.bus.keys.point("*"), lambda: list(self.latest.items()))
        self._thread.start()

    def _warm_up_from_bus(self) -> None:
        """Fuse the last seconds the acquisition nodes kept (lvmd.recent): run once at start, after
        the live subscription is up, so nothing falls between the two."""
        try:
            replies = self.bus.get(self.bus.keys.obs("*"), timeout_s=WARM_UP_TIMEOUT_S, every_reply=True)
        except Exception:  # no warm-up is a slower start, not a failure
            log.warning("querying recent observations failed", exc_info=True)
            return
        parsed = [(obs, key) for key, payload in replies if (obs := self._read(key, payload)) is not None]
        parsed.sort(key=lambda x: x[0].t_ns)
        closed = []
        for obs, key in parsed:
            self._warm.add((obs.sensor, obs.seq, obs.t_ns))
            closed += self.place(obs, key, warm=True)
        self.counters["warm_up_observations"] += len(parsed)
        self._publish(closed)
        if parsed:
            log.info("warm-up: %d recent observation(s) from the acquisition nodes", len(parsed))

    def _on_sample(self, key: str, payload: bytes) -> None:
        if not self.shedder.admit(key, payload):
            return
        try:
            self._q.put_nowait((key, payload))
        except queue.Full:
            self.counters["queue_full"] += 1
            self.reports.note("overload", key, error="fusion queue full; observation dropped")

    def ingest(self, key: str, payload: bytes) -> list:
        """Validate one sample and place it; returns epochs it closed. Bad samples are reported."""
        obs = self._read(key, payload)
        return [] if obs is None else self.place(obs, key)

    def _read(self, key: str, payload: bytes) -> Observation | None:
        """The observation of a sample, or None after counting and reporting why not."""
        try:
            return Observation.from_json(payload)
        except WireError as e:
            self._reject("bad_samples", "rejected_input", key, error=str(e.located(key)), sample=payload[:80].hex())
        except Exception as e:  # no sample may stop fusion; a parser bug is reported
            log.exception("an observation on %s could not be read", key)
            self._reject("bad_samples", "rejected_input", key, error=f"unreadable: {e!r}", sample=payload[:80].hex())
        return None

    def _reject(self, counter: str, event: str, key: str, **fields: Any) -> None:
        """A sample that cannot be fused: counted, reported aggregated, and held against its key."""
        self.counters[counter] += 1
        self.shedder.bad(key)
        self.reports.note(event, key, **fields)

    def place(self, obs: Observation, key: str, warm: bool = False) -> list:
        """Check an observation against this node's site and partition and hand it to fusion;
        returns the epochs it closed. `warm`: from the warm-up query (not late, however old)."""
        if self._warm and not warm and (obs.sensor, obs.seq, obs.t_ns) in self._warm:
            self.counters["warm_up_duplicates"] += 1  # had it from the warm-up already
            return []
        self.gaps.see(stream_of(obs), obs.seq)
        if self.targets is not None and obs.target not in self.targets:
            self.counters["other_partition"] += 1  # another fusion node's target
            return []
        if obs.site != self.site.name:
            self._reject("wrong_site", "rejected_input", key, error=f"site {obs.site!r} is not {self.site.name!r}")
            return []
        if obs.sensor not in self.site.sensors:
            error = f"sensor {obs.sensor!r} is not declared in {self.site.source}"
            self._reject("unknown_sensor", "unknown_sensor", key, sensor=obs.sensor, error=error)
            return []
        if obs.kind not in SUPPORTED_KINDS:
            # published for every subscriber; fusion does not use this kind yet: said per sensor at
            # most every NOT_FUSED_PERIOD_S, with the count, so a late subscriber learns it too
            self.counters[f"not_fused:{obs.sensor}"] += 1
            now = time.monotonic()
            if now - self._not_fused.get(obs.sensor, -1e9) >= NOT_FUSED_PERIOD_S:
                self._not_fused[obs.sensor] = now
                self.bus.diag(
                    "fusion",
                    "not_fused",
                    sensor=obs.sensor,
                    kind=obs.kind,
                    count=self.counters[f"not_fused:{obs.sensor}"],
                    error=f"kind {obs.kind!r} observations are published but not fused by this version",
                )
            return []
        if obs.target is None and obs.kind != "angles":
            error = "target null is only meaningful for angular (camera) observations"
            self._reject("no_target", "rejected_input", key, error=error)
            return []
        now = self.now_ns()
        late_ns = self.core.window_ns + int(2 * EPOCH_GRACE_S * 1e9)
        if not warm and now - obs.t_ns > late_ns and not self.core.would_join(obs):
            # its epoch was fused already: counted and reported (every 5 s), not fused alone
            self.counters["late_observations"] += 1
            if now / 1e9 - self._late_said >= NOT_FUSED_PERIOD_S:
                self._late_said = now / 1e9
                self.bus.diag(
                    "fusion",
                    "late_observations",
                    count=self.counters["late_observations"],
                    sensor=obs.sensor,
                    lateness_s=round((now - obs.t_ns) / 1e9, 3),
                    error="observation arrived after its epoch was fused",
                )
            return []
        self.counters["observations"] += 1
        try:
            epochs, tracked = self.core.add(obs)
        except Exception as e:  # one observation must not stop fusion
            self.counters["fusion_errors"] += 1
            log.exception(
                "placing an observation of %s failed", obs.sensor, extra={"sensor": obs.sensor, "event": "fusion_error"}
            )
            self.bus.diag("fusion", "fusion_error", sensor=obs.sensor, error=repr(e))
            return []
        self._emit(tracked)
        return epochs

    def _gap_report(self, event: str, fields: dict[str, Any]) -> None:
        self.counters[event] += 1
        (log.info if event == "seq_reset" else log.warning)(
            "%s", fields["error"], extra={"sensor": fields["sensor"], "event": event}
        )
        self.bus.diag("fusion", event, **fields)

    def _emit(self, points: list[FusedPoint]) -> None:
        for p in points:
            self.counters[f"points:{p.verdict}"] += 1
            key, payload = self.bus.keys.point(p.target), p.to_json()
            self.latest[key] = payload
            t = time.perf_counter()
            self.bus.put(key, payload)
            self.busy["put_s"] += time.perf_counter() - t
            if self.on_point is not None:
                try:
                    self.on_point(p)
                except Exception:
                    log.exception("point callback failed")

    def _publish(self, epochs: list) -> None:
        if not epochs:
            return
        for report in self.core.fuse(epochs):
            for problem in report.problems:
                self.bus.diag("fusion", "unusable_observation", error=problem)
            self._emit(report.points)

    def _main(self) -> None:
        grace_ns = int((EPOCH_GRACE_S) * 1e9)
        next_status = time.monotonic()
        if self.warm_up:
            self._warm_up_from_bus()
        while not self._stop.is_set():
            self.heartbeat = time.monotonic()
            if self.heartbeat >= self._next_flush:  # aggregated reports out, quiet keys trusted again
                self._next_flush = self.heartbeat + REPORT_FLUSH_S
                self.reports.flush()
                self.shedder.release_quiet()
            if time.monotonic() >= next_status:
                next_status += STATUS_PERIOD_S
                self.gaps.flush()
                self.publish_status()
            closed = []
            t, t1 = time.perf_counter(), None
            try:
                item = self._q.get(timeout=0.05)
                t1 = time.perf_counter()
                self.busy["wait_s"] += t1 - t
                closed += self.ingest(*item)
                for _ in range(MAX_BATCH - 1):  # drain what is waiting: one batched solve for all
                    closed += self.ingest(*self._q.get_nowait())
            except queue.Empty:
                self._warm.clear()  # the samples queued during the warm-up are in
                if t1 is None:
                    self.busy["wait_s"] += time.perf_counter() - t
                else:
                    self.busy["ingest_s"] += time.perf_counter() - t1
                # caught up: epochs whose window has passed on the wall clock are complete. (While a
                # backlog is drained, epochs close only by the observations' own times.)
                now = self.now_ns()
                closed += self.core.flush(now - grace_ns)
                static_ready = now - grace_ns - 2 * self.core.window_ns
            else:
                static_ready = None
                self.busy["ingest_s"] += time.perf_counter() - t1
            try:
                t2 = time.perf_counter()
                self._publish(closed)
                self.busy["fuse_s"] += time.perf_counter() - t2
                if static_ready is not None:
                    self._emit(self.core.flush_static(static_ready))
            except Exception as e:  # one bad epoch must not stop fusion
                self.counters["fusion_errors"] += 1
                log.exception("fusing %d epoch(s) failed", len(closed))
                self.bus.diag("fusion", "fusion_error", error=repr(e))

    def status(self) -> dict[str, Any]:
        """The fusion loop's own status sample (on status/fusion every second)."""
        return {
            "device": "fusion",
            "role": "fuse",
            "queue": self._q.qsize(),
            "counters": {**self.counters, **{k: v for k, v in self.shedder.counters.items() if v}},
            "quarantined": self.shedder.quarantined,
            "tracker": dict(self.core.tracker.counters),
            "tracks": sorted(self.core.tracker.tracks),
            "sequence": self.gaps.summary(),
            "busy_s": {k: round(v, 3) for k, v in self.busy.items()},
            "t_ns": time.time_ns(),
        }

    def publish_status(self) -> None:
        try:
            self.bus.put_json(self.bus.keys.status("fusion"), self.status())
        except Exception:  # status must never stop fusion
            log.debug("fusion status publish failed", exc_info=True)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for q in (self._sub, self._point_q):
            if q is not None:
                q.undeclare()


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
        self.supervisors = (
            [
                DeviceSupervisor(d, site, self.bus, io_for(d.id) if io_for else None, self.recent)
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

    def start(self) -> None:
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._queryables.append(self.bus.serve_config(self.site.to_json_dict()))
        if self.recent is not None:
            self._queryables.append(self.bus.serve(self.bus.keys.obs("*"), self.recent.replies))
        if self.fusion is not None:
            self.fusion.start()
        for s in self.supervisors:
            s.start()
        threading.Thread(target=self._status_loop, name="status", daemon=True).start()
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
                if self.healthy():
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
        if self.fusion is not None:
            self.fusion.stop()
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:
                log.debug("undeclaring a queryable failed", exc_info=True)
        self.bus.close()
