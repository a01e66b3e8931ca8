"""The live fusion loop: every observation of the site from the bus, admitted
(lvmd.fusion.admission), placed into epochs or tracks (lvmd.fusion.core), fused and published as
points, with its own status sample and aggregated reports of rejected input (lvmd.intake)."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from typing import Any

from lvmd import obsbatch, obscolumns, obsnode
from lvmd.bus import Bus
from lvmd.errors import WireError
from lvmd.fusion.admission import refusal
from lvmd.fusion.core import FusionCore
from lvmd.fusion_columnar import ColumnarIntake
from lvmd.intake import DiagAggregator, Shedder
from lvmd.model import FusedPoint, Observation
from lvmd.plainobs import PlainReader
from lvmd.pointbatch import PointPublisher
from lvmd.sequence import GapTracker, stream_name, stream_of
from lvmd.site import Site

log = logging.getLogger("lvmd.daemon")

STATUS_PERIOD_S = 1.0
#: Extra wait after an epoch's window before it is fused, for observations still in flight (a
#: rotary-laser revolution is reported after it ends; a loaded host delays some drivers).
EPOCH_GRACE_S = 0.25
NOT_FUSED_PERIOD_S = 5.0
#: How long a starting fusion node waits for the acquisition nodes' recent observations.
WARM_UP_TIMEOUT_S = 1.0
#: Observations taken off the queue per fusion step.
MAX_BATCH = 2000
#: How often the fusion loop publishes its aggregated input reports (lvmd.intake).
REPORT_FLUSH_S = 0.05


def _where(key: str, part: int | None) -> str:
    """Where a batch is, for its errors: its key, and its part of a node sample."""
    return key if part is None else f"{key} part {part}"


#: The row fields a partition reads of another partition's batch (`_other_partition`).
_SKIP_FIELDS = ["sensor", "target", "nulls", "seq"]


class FusionLoop(ColumnarIntake):
    """Subscribes to every observation of the site, builds epochs, fuses and publishes points."""

    def __init__(
        self,
        site: Site,
        bus: Bus,
        on_point: Callable[[FusedPoint], None] | None = None,
        now_ns: Callable[[], int] = time.time_ns,
        targets: set[str] | None = None,
        warm_up: bool = True,
        columnar: bool = True,
        plain_obs: bool | None = None,
    ) -> None:
        self.site = site
        #: read lvm.obs/1 on obs/* always (True), or only while a publisher announces it (False);
        #: None: always on a site with no [[device]], which is fed from outside (lvmd.plainobs)
        self.plain_obs = not site.devices if plain_obs is None else plain_obs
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
        #: tracked rows of a batch go from its columns to the tracker (`_place_columns`), on a site
        #: with dynamic targets (elsewhere every row is decoded anyway); False: every row becomes an
        #: `Observation` first (the reference the columnar path is tested against)
        self.columnar = columnar and self.core.tracker.in_use
        if self.columnar:
            obscolumns.kernels()  # compiled (or loaded) now, not on the first batch
        self.counters: Counter[str] = Counter()
        #: Sequence gaps per sensor on the bus (lvmd.sequence): lost observations are reported.
        self.gaps = GapTracker(self._gap_report)
        #: Seconds spent per activity (in the status sample): where a loaded loop's time goes.
        self.busy: defaultdict[str, float] = defaultdict(float)
        self._not_fused: dict[str, float] = {}
        self._late_said = 0.0
        self._q: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=100_000)
        #: Rejected input is reported aggregated (first sample of each key and second, then a count),
        #: and bad samples are shed in the receive thread (lvmd.intake).
        self.reports = DiagAggregator(lambda event, fields: self.bus.diag("fusion", event, **fields))
        self.shedder = Shedder(self.reports)
        self._next_flush = 0.0
        self._sub: PlainReader | None = None
        self._batch_sub = None
        self._node_sub = None
        self._point_q = None
        #: The newest point of each target by its point/ key (answered as lvm.point/1 on a query of
        #: point/*: a late subscriber's state), serialised when asked.
        self.latest: dict[str, FusedPoint] = {}
        #: lvm.point/1 per point, or lvm.pointbatch/1 per target and step (`[zenoh] point_wire`)
        self.points = PointPublisher(bus, site.zenoh.point_wire)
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
        self._sub = PlainReader(self.bus, self._on_sample, always=self.plain_obs)
        self._batch_sub = self.bus.subscribe(self.bus.keys.obsbatch("*"), self._on_sample)
        self._node_sub = self.bus.subscribe(self.bus.keys.obsnode("*"), self._on_sample)
        self._point_q = self.bus.serve(
            self.bus.keys.point("*"), lambda: [(k, p.to_json()) for k, p in list(self.latest.items())]
        )
        self._thread.start()

    def _warm_up_from_bus(self) -> None:
        """Fuse the last seconds the acquisition nodes kept (lvmd.recent): run once at start, after
        the live subscription is up, so nothing falls between the two."""
        try:
            replies = self.bus.get(self.bus.keys.obsbatch("*"), timeout_s=WARM_UP_TIMEOUT_S, every_reply=True)
            replies += self.bus.get(self.bus.keys.obs("*"), timeout_s=WARM_UP_TIMEOUT_S, every_reply=True)
        except Exception:  # no warm-up is a slower start, not a failure
            log.warning("querying recent observations failed", exc_info=True)
            return
        parsed = [(obs, key) for key, payload in replies for obs in self._read_any(key, payload)]
        parsed.sort(key=lambda x: x[0].t_ns)
        closed = []
        for obs, key in parsed:
            self._warm.add((obs.sensor, obs.seq, obs.t_ns))
            closed += self.place(obs, key, warm=True)
        self.counters["warm_up_observations"] += len(parsed)
        self._publish(closed)
        self._flush_points()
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
        """Validate one sample (an observation, a batch or a node sample) and place what it holds;
        returns the epochs it closed. Bad samples and bad rows of a batch are reported."""
        if "/obsbatch/" in key:
            return self._ingest_batch(key, payload)
        if "/obsnode/" in key:
            return self._ingest_node(key, payload)
        obs = self._read(key, payload)
        return [] if obs is None else self.place(obs, key)

    def _read_any(self, key: str, payload: bytes) -> list[Observation]:
        """The valid observations of a sample, as objects (the warm-up sorts them by time)."""
        if "/obsbatch/" in key:
            opened = self._open_batch(key, payload, None, columnar=False)
            return [] if opened is None else opened[1]
        obs = self._read(key, payload)
        return [] if obs is None else [obs]

    def _open_batch(
        self, key: str, payload: bytes, part: int | None, columnar: bool
    ) -> tuple[obscolumns.Columns | None, list[Observation]] | None:
        """A batch read: (its checked columns, []) when `columnar` and every row passes
        (lvmd.obscolumns), else (None, its valid observations) with each refused row counted and
        reported at `key` (and the `part` of a node sample); None when the batch is refused
        whole (counted and reported) or holds other partitions' targets only."""
        try:
            batch = obsbatch.read_batch(payload)
            if self.targets is not None and self._other_partition(batch):
                return None
            cols = self._columns(batch) if columnar else None
            obs, bad = ([], []) if cols is not None else obsbatch.decode_batch(batch)
        except WireError as e:
            where = _where(key, part)
            self._reject("bad_batches", "rejected_input", key, error=str(e.located(where)), sample=payload[:80].hex())
            return None
        except Exception as e:  # no sample may stop fusion; a decoder bug is reported
            log.exception("a batch on %s could not be read", _where(key, part))
            self._reject("bad_batches", "rejected_input", key, error=f"unreadable: {e!r}", sample=payload[:80].hex())
            return None
        for row, why in bad:
            self._reject("bad_samples", "rejected_input", key, error=str(why.located(f"{_where(key, part)} row {row}")))
        self.counters["batches"] += 1
        return cols, obs

    def _ingest_batch(self, key: str, payload: bytes, part: int | None = None) -> list:
        """Place a batch's observations (`part`: its place in a node sample); returns the epochs
        they closed."""
        opened = self._open_batch(key, payload, part, self.columnar)
        if opened is None:
            return []
        cols, obs = opened
        if cols is not None:
            return self._place_columns(key, cols)
        return [epoch for o in obs for epoch in self.place(o, key)]

    def _ingest_node(self, key: str, payload: bytes) -> list:
        """Place the observations of a node sample's batches (lvm.obsnode/1); a refused sample is
        counted and reported whole, a refused batch in it alone (the others are placed)."""
        try:
            parts = obsnode.split(payload)
        except WireError as e:
            self._reject("bad_batches", "rejected_input", key, error=str(e.located(key)), sample=payload[:80].hex())
            return []
        self.counters["node_samples"] += 1
        closed = []
        for i, part in enumerate(parts):
            closed += self._ingest_batch(key, part, i)
        return closed

    def _other_partition(self, batch: obsbatch.Batch) -> bool:
        """True for a batch of other nodes' targets only (`--targets`): its rows are not decoded,
        only their sequence numbers are accounted (every node reports gaps, as for single samples),
        so N partitions do not each decode every batch. False: decode it (a row with an index
        outside its table is left to the decoder, which refuses it)."""
        h = batch.header
        assert self.targets is not None
        if self.targets.intersection(h["targets"]):
            return False
        names, tnames = h["sensors"], h["targets"]
        rows = batch.rows()[_SKIP_FIELDS].tolist()  # (sensor, target, nulls, seq) per row, in one call
        for s_i, t_i, nulls, _ in rows:
            if s_i >= len(names) or (not nulls & obsbatch.NULL_TARGET and t_i >= len(tnames)):
                return False
        self.gaps.see_all(
            (stream_name(names[s_i], None if nulls & obsbatch.NULL_TARGET else tnames[t_i]), seq)
            for s_i, t_i, nulls, seq in rows
        )
        self.counters["other_partition"] += batch.n
        self.counters["batches"] += 1
        return True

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
        refused = refusal(self.site, obs, check_cov=False)  # from_json checked the covariance
        if refused is not None:
            if refused.bad:
                fields = {"sensor": obs.sensor} if refused.reason == "unknown_sensor" else {}
                event = "unknown_sensor" if refused.reason == "unknown_sensor" else "rejected_input"
                self._reject(refused.reason, event, key, error=refused.error, **fields)
            else:
                self._not_fused_kind(obs)
            return []
        if not warm and self.core.is_late(obs):
            # its epoch was fused already: counted and reported (every 5 s), not fused alone
            now = self.now_ns()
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
            self._fusion_error(obs.sensor, e)
            return []
        self._emit(tracked)
        return epochs

    def _fusion_error(self, sensor: str, e: Exception) -> None:
        self.counters["fusion_errors"] += 1
        log.exception("placing an observation of %s failed", sensor, extra={"sensor": sensor, "event": "fusion_error"})
        self.bus.diag("fusion", "fusion_error", sensor=sensor, error=repr(e))

    def _not_fused_kind(self, obs: Observation) -> None:
        """A kind published for every subscriber that fusion does not use yet: said per sensor at
        most every NOT_FUSED_PERIOD_S, with the count, so a late subscriber learns it too."""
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

    def _gap_report(self, event: str, fields: dict[str, Any]) -> None:
        self.counters[event] += 1
        (log.info if event == "seq_reset" else log.warning)(
            "%s", fields["error"], extra={"sensor": fields["sensor"], "event": event}
        )
        self.bus.diag("fusion", event, **fields)

    def _emit(self, points: list[FusedPoint]) -> None:
        for p in points:
            self.counters[f"points:{p.verdict}"] += 1
            self.latest[self.bus.keys.point(p.target)] = p
            t = time.perf_counter()
            self.points.add(p)
            self.busy["put_s"] += time.perf_counter() - t
            if self.on_point is not None:
                try:
                    self.on_point(p)
                except Exception:
                    log.exception("point callback failed")

    def _flush_points(self) -> None:
        t = time.perf_counter()
        self.points.flush()
        self.busy["put_s"] += time.perf_counter() - t

    def _publish(self, epochs: list) -> None:
        if not epochs:
            return
        for report in self.core.fuse(epochs):
            for problem in report.problems:
                self.bus.diag("fusion", "unusable_observation", error=problem)
            for pose in report.poses:
                self.counters[f"poses:{pose.verdict}"] += 1
                self.bus.put(self.bus.keys.pose(pose.body), pose.to_json())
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
            static_ready: int | None = None
            t, t1 = time.perf_counter(), None
            item: tuple[str, bytes]
            try:
                item = self._q.get(timeout=0.05)
                t1 = time.perf_counter()
                self.busy["wait_s"] += t1 - t
                closed += self.ingest(*item)
                for _ in range(MAX_BATCH - 1):  # drain what is waiting: one batched solve for all
                    closed += self.ingest(*self._q.get_nowait())
                    if self.points.due():  # held points go out within MAX_AGE_S of a long drain
                        self._flush_points()
            except queue.Empty:
                self._warm.clear()  # the samples queued during the warm-up are in
                if t1 is None:
                    self.busy["wait_s"] += time.perf_counter() - t
                else:
                    self.busy["ingest_s"] += time.perf_counter() - t1
                # caught up: epochs whose window has passed on the wall clock are complete. (While a
                # backlog is drained, epochs close only by the observations' own times.)
                now = self.now_ns()
                closed += self.core.flush_epochs(now - grace_ns)
                static_ready = now - grace_ns - 2 * self.core.window_ns
            else:
                self.busy["ingest_s"] += time.perf_counter() - (t1 or t)
            try:
                t2 = time.perf_counter()
                self._publish(closed)
                self.busy["fuse_s"] += time.perf_counter() - t2
                if static_ready is not None:
                    self._emit(self.core.flush_modes(static_ready))
                self._flush_points()
            except Exception as e:  # one bad epoch must not stop fusion
                self.counters["fusion_errors"] += 1
                log.exception("fusing %d epoch(s) failed", len(closed))
                self.bus.diag("fusion", "fusion_error", error=repr(e))

    def status(self) -> dict[str, Any]:
        """The fusion loop's own status sample (on status/fusion every second)."""
        return {
            "device": "fusion",
            "role": "fuse",
            "partition": sorted(self.targets) if self.targets is not None else None,
            "queue": self._q.qsize(),
            "counters": {
                **self.counters,
                **self.points.counters,
                **{k: v for k, v in self.shedder.counters.items() if v},
                **({"json_copies_skipped": self._sub.copies_skipped} if self._sub and self._sub.copies_skipped else {}),
            },
            # whether it holds a subscription on obs/* (a lvm.obs/1-only publisher is alive: lvmd.plainobs)
            "reads_obs_json": bool(self._sub and self._sub.subscribed),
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
        for q in (self._sub, self._batch_sub, self._node_sub, self._point_q):
            if q is not None:
                q.undeclare()
