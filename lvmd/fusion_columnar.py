"""The fusion loop's columnar intake (issue 13 item 2; docs/architecture.md, "fusion in"): the rows
of a checked batch (lvmd.obscolumns) go to the tracker from their columns where `place` would
have sent their `Observation` to it anyway, without making one. A part of `FusionLoop`, kept apart
so that the loop's module stays one screenful of intake, placing and publishing."""

from __future__ import annotations

import logging
from collections import Counter
from typing import TYPE_CHECKING, Any

from lvmd import obsbatch, obscolumns
from lvmd.fusion import kalman
from lvmd.fusion.admission import SUPPORTED_KINDS
from lvmd.fusion.core import FusionCore
from lvmd.model import FusedPoint, Observation
from lvmd.sequence import GapTracker, stream_name
from lvmd.site import Site

log = logging.getLogger("lvmd.daemon")

#: Kind index of a batch row (lvmd.obsbatch.KINDS) → the tracker's kind code, for the kinds it takes.
_TRACKED_KINDS = {obsbatch.KIND_INDEX[k]: kalman.KIND_CODES[k] for k in SUPPORTED_KINDS}


class ColumnarIntake:
    """`FusionLoop`'s columnar methods; what they use of the loop is declared here."""

    site: Site
    core: FusionCore
    gaps: GapTracker
    counters: Counter[str]
    targets: set[str] | None
    columnar: bool
    _warm: set[tuple[str, int, int]]

    if TYPE_CHECKING:  # the loop's own methods

        def place(self, obs: Observation, key: str, warm: bool = False) -> list: ...
        def _emit(self, points: list[FusedPoint]) -> None: ...
        def _reject(self, counter: str, event: str, key: str, **fields: Any) -> None: ...
        def _fusion_error(self, sensor: str, e: Exception) -> None: ...

    def _columns(self, batch: obsbatch.Batch) -> obscolumns.Columns | None:
        """`obscolumns.columns`; should it fail (a bug, a compiler that cannot run here), the loop
        says so once and fuses row by row from then on: the row path is the reference."""
        try:
            return obscolumns.columns(batch)
        except Exception:
            log.exception("the columnar row check failed: fusing every batch row by row from now on")
            self.columnar = False
            self.counters["columnar_failed"] += 1
            return None

    def _place_columns(self, key: str, cols: obscolumns.Columns) -> list:
        """`place` for every row of a checked batch, without an `Observation` per row where none is
        needed: a row of a tracked target (dynamic mode, a running track, this node's partition, a
        declared sensor, a kind the tracker takes) goes from its columns to `Tracker.update_row`,
        the step `place` → `FusionCore.add` → `DynamicMode.observe` takes for it. Every other row
        (no track yet, an epoch or static target, an unknown sensor, an unfused kind, the warm-up's
        window, another site) is decoded and placed as before. Returns the epochs closed."""
        h = cols.batch.header
        decoded: list[Observation] | None = None
        if self._warm or h["site"] != self.site.name:
            decoded = self._decoded(key, cols)
            return [epoch for o in decoded or () for epoch in self.place(o, key)]
        sensors, targets = h["sensors"], h["targets"]
        known = [s in self.site.sensors for s in sensors]
        dynamic = self.core.dynamic
        mine = [(self.targets is None or t in self.targets) and self.core.mode_for(t) is dynamic for t in targets]
        tracker, tracks = self.core.tracker, self.core.tracker.tracks
        closed, fast = [], 0
        for i, (t_ns, seq, s_i, t_i, k_i) in enumerate(
            zip(cols.t_ns, cols.seq, cols.sensor, cols.target, cols.kind, strict=True)
        ):
            code = _TRACKED_KINDS.get(k_i)
            if code is not None and t_i >= 0 and known[s_i] and mine[t_i] and targets[t_i] in tracks:
                sensor, target = sensors[s_i], targets[t_i]
                self.gaps.see(stream_name(sensor, target), seq)
                self.counters["observations"] += 1
                fast += 1
                try:
                    points = tracker.update_row(target, t_ns, sensor, code, cols.v[i], cols.cov[i])
                except Exception as e:  # one observation must not stop fusion
                    self._fusion_error(sensor, e)
                    continue
                self._emit(points)
                continue
            if decoded is None:
                decoded = self._decoded(key, cols)
                if decoded is None:
                    break
            closed += self.place(decoded[i], key)
        self.counters["columnar_observations"] += fast
        return closed

    def _decoded(self, key: str, cols: obscolumns.Columns) -> list[Observation] | None:
        """Every row of a checked batch as an `Observation` (row i at index i); None, reported,
        should the decoder disagree with `obscolumns` (it may not: tests/unit/lvmd/test_obscolumns.py)."""
        try:
            obs, bad = obsbatch.decode_batch(cols.batch)
            if bad or len(obs) != cols.batch.n:
                raise RuntimeError(f"{len(bad)} row(s) refused by the decoder that the columns accepted")
        except Exception as e:
            log.exception("a checked batch on %s could not be decoded", key)
            self._reject("bad_batches", "rejected_input", key, error=f"unreadable: {e!r}")
            return None
        return obs
