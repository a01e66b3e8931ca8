"""The columnar path (issue 13 item 2, lvmd.obscolumns and FusionLoop._place_columns): the
compiled row check accepts exactly the batches the row decoder accepts whole, its columns are the
decoder's fields, and the fusion loop publishes, point for point and byte for byte, what it
publishes with an `Observation` per row."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lvmd import obsbatch, obscolumns, obsnode
from lvmd.errors import WireError
from lvmd.fusion_loop import FusionLoop
from lvmd.model import Observation
from lvmd.record import replayed_observations
from lvmd.site import parse_site
from tests.support import GOLDEN
from tests.unit.lvmd.test_obsbatch import batches

#: Row fields a mutation may set, and values near and beyond what lvm.obs/1 accepts.
EDGE_FLOATS = [0.0, -0.0, 1e-300, -1e-300, 5e-324, 1.0, -1.0, 1e300, np.inf, -np.inf, np.nan, 2.0**63, -(2.0**63)]


def _payload(b: obsbatch.Batch, rows: np.ndarray, payload: bytes) -> bytes:
    return payload[: len(payload) - len(b.body)] + rows.tobytes()


def _decoder_verdict(payload: bytes):
    """What the row decoder says: the observations when it accepts every row, else None."""
    try:
        obs, bad = obsbatch.decode(payload)
    except WireError:
        return None
    return None if bad else obs


def _agree(payload: bytes) -> bool:
    """columns() and the decoder agree on `payload`; True when both accepted it."""
    want = _decoder_verdict(payload)
    cols = obscolumns.columns(obsbatch.read_batch(payload))
    assert (cols is None) == (want is None)
    if cols is None:
        return False
    h = cols.batch.header
    for i, o in enumerate(want):
        k = len(o.components)
        assert (cols.t_ns[i], cols.seq[i]) == (o.t_ns, o.seq)
        assert h["sensors"][cols.sensor[i]] == o.sensor
        assert (None if cols.target[i] < 0 else h["targets"][cols.target[i]]) == o.target
        assert obsbatch.KINDS[cols.kind[i]] == o.kind
        assert cols.v[i, :k].tolist() == [o.values[c] for c in o.components]
        assert np.array_equal(cols.cov[i, :k, :k], o.cov)
    return True


@settings(max_examples=300, deadline=None)
@given(batches())
def test_valid_batches_give_the_decoders_fields(obs):
    assert _agree(obsbatch.encode(obs, "dev-1"))


@pytest.mark.slow  # 600 hypothesis examples (12 s)
@settings(max_examples=600, deadline=None)
@given(batches(), st.data())
def test_a_mutated_row_is_refused_by_both_or_neither(obs, data):
    """One field of one row set to an edge value: an index past its table, an unknown null bit, a
    non-finite or non-positive value, a covariance entry that breaks symmetry (by less and more
    than the 1e-9 tolerance) or definiteness."""
    payload = obsbatch.encode(obs, "dev-1")
    b = obsbatch.read_batch(payload)
    rows = b.rows().copy()
    i = data.draw(st.integers(0, b.n - 1))
    field = data.draw(st.sampled_from(["sensor", "target", "flags", "kind", "nulls", "v", "cov", "t_ns", "t_device_f"]))
    if field in ("sensor", "target", "flags"):  # at, just inside and just past the table's end
        size = len(b.header[{"sensor": "sensors", "target": "targets", "flags": "flags"}[field]])
        rows[field][i] = data.draw(st.sampled_from([0, max(size - 1, 0), size, size + 1]))
        if field == "target" and data.draw(st.booleans()):
            rows["nulls"][i] &= ~np.uint8(obsbatch.NULL_TARGET)
    elif field == "kind":
        rows[field][i] = data.draw(st.integers(0, len(obsbatch.KINDS) + 1))
    elif field == "nulls":
        rows[field][i] = data.draw(st.integers(0, 255))
    elif field == "t_ns":
        rows[field][i] = data.draw(st.integers(-(2**63), 2**63 - 1))
    elif field == "t_device_f":
        rows["nulls"][i] |= obsbatch.FLOAT_T_DEVICE
        rows["nulls"][i] &= ~np.uint8(obsbatch.NULL_T_DEVICE)
        rows[field][i] = data.draw(st.sampled_from(EDGE_FLOATS))
    elif field == "v":
        rows["v"][i, data.draw(st.integers(0, 2))] = data.draw(st.sampled_from(EDGE_FLOATS))
    else:
        r, c = data.draw(st.integers(0, 2)), data.draw(st.integers(0, 2))
        how = data.draw(st.sampled_from(["edge", "asymmetric", "scaled"]))
        cell = rows["cov"][i]
        if how == "edge":
            cell[r, c] = data.draw(st.sampled_from(EDGE_FLOATS))
        elif how == "asymmetric":  # around the 1e-9 relative tolerance
            top = np.abs(cell).max()
            cell[r, c] = cell[c, r] + data.draw(st.sampled_from([0.5e-9, 0.999e-9, 1.001e-9, 2e-9, -2e-9])) * top
        else:  # towards singular: a row made a multiple of another
            cell[r, :] = cell[c, :] * data.draw(st.sampled_from([1.0, 1.0 + 1e-12, -1.0]))
    _agree(_payload(b, rows, payload))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(st.floats(-1e3, 1e3), min_size=9, max_size=9), min_size=1, max_size=8))
def test_arbitrary_hybrid_covariances_are_judged_alike(cells):
    """Any 3 × 3 numbers as a hybrid observation's covariance (most are not symmetric positive
    definite): the compiled check and the decoder's take the same decision on every one."""
    payload = obsbatch.encode(_hybrid_rows(len(cells)), "dev-1")
    b = obsbatch.read_batch(payload)
    rows = b.rows().copy()
    for i, c in enumerate(cells):
        m = np.array(c).reshape(3, 3)
        rows["cov"][i] = (m + m.T) / 2 if i % 2 else m  # half of them symmetric
    _agree(_payload(b, rows, payload))


def _hybrid_rows(n):
    return [
        Observation("lab", "lt-1", "A", 10**18 + i, i + 1, "hybrid", {"d": 5.0, "theta": 0.1, "phi": 0.2},
                    np.diag([1e-10, 1e-8, 1e-8]), {"s": "x"})
        for i in range(n)
    ]


def test_a_raw_string_index_past_its_table_is_refused_by_both():
    payload = obsbatch.encode(_hybrid_rows(3), "dev-1")
    b = obsbatch.read_batch(payload)
    assert b.raw_cols == ((("s",), "s"),)
    rows = b.rows().copy()
    rows['r:["s"]'][1] = len(b.header["strings"])
    assert not _agree(_payload(b, rows, payload))
    assert _agree(payload)


# --- the fusion loop: the columnar path against an Observation per row ----------------------------

class _Bus:
    class keys:  # stands in for lvmd.bus.Keys
        point = staticmethod(lambda t: f"p/{t}")
        pose = staticmethod(lambda t: f"q/{t}")

    def __init__(self):
        self.out, self.said = [], []

    def put(self, key, payload, attachment=None):
        self.out.append((key, payload))

    def diag(self, scope, event, **f):
        if event != "not_fused":  # said at most every 5 s of the wall clock: not comparable
            self.said.append((event, sorted(f.items())))


@pytest.fixture(scope="module")
def workshop():
    """The golden workshop session's observations, every target dynamic with a point per update,
    and its observations as batches per sensor (up to 4 rows) in an arrival order that is late by
    0–40 ms per batch: out-of-order updates, re-runs and retrodictions all happen."""
    _, obs = replayed_observations(str(GOLDEN / "workshop"))
    doc = tomllib.loads((GOLDEN / "workshop" / "site.toml").read_text())
    doc.setdefault("fusion", {}).update(mode="dynamic", dynamic_rate_hz=0.0)
    site = parse_site(doc, "workshop.toml")
    rng = np.random.default_rng(13)
    runs, run = [], []
    for o in sorted(obs, key=lambda o: o.t_ns):
        if run and (run[-1].sensor != o.sensor or len(run) == 4):
            runs.append(run)
            run = []
        run.append(o)
    runs.append(run)
    arrivals = sorted((r[-1].t_ns + int(rng.uniform(0, 0.04) * 1e9), k) for k, r in enumerate(runs))
    samples = [(t, f"lvm/@v1/{site.name}/obsbatch/{runs[k][0].sensor}", obsbatch.encode(runs[k])) for t, k in arrivals]
    return site, samples


def _fused(site, samples, columnar, targets=None):
    bus = _Bus()
    clock = [samples[0][0]]
    loop = FusionLoop(site, bus, now_ns=lambda: clock[0], warm_up=False, columnar=columnar, targets=targets)
    # every report of rejected input, as noted (their publication is aggregated by the wall clock),
    # and gap reports rate-limited by the stream's own time, not the wall clock: both runs alike
    loop.reports.note = lambda event, key, **f: bus.said.append((event, key, sorted(f.items())))
    loop.gaps.clock = lambda: clock[0] / 1e9
    for t, key, payload in samples:
        clock[0] = t
        loop._publish(loop.ingest(key, payload))
    loop._flush_points()
    counters = {k: v for k, v in loop.counters.items() if k != "columnar_observations"}
    return bus, counters, loop


def test_the_columnar_loop_publishes_what_the_row_loop_publishes(workshop):
    site, samples = workshop
    ref_bus, ref_counts, ref = _fused(site, samples, columnar=False)
    bus, counts, loop = _fused(site, samples, columnar=True)
    assert bus.out == ref_bus.out and len(bus.out) > 2000
    assert counts == ref_counts and bus.said == ref_bus.said
    assert loop.core.tracker.counters == ref.core.tracker.counters
    t = loop.core.tracker.counters
    assert t["reordered"] > 0 and t["retrodicted"] > 0 and t["gated"] >= 0  # the late paths ran
    # most rows took the columns (the rest: before their track started, tilt, unlabelled blobs)
    assert loop.counters["columnar_observations"] > 0.6 * loop.counters["observations"]
    assert ref.counters.get("columnar_observations", 0) == 0


def test_bad_rows_unknown_sensors_node_samples_and_partitions_agree(workshop):
    """The same with a refused row in some batches (the batch goes row by row, the row is reported),
    rows of an undeclared sensor among good ones, the batches in node samples, and a partition."""
    site, samples = workshop
    rng = np.random.default_rng(7)
    mixed = []
    for k, (t, key, payload) in enumerate(samples):
        b = obsbatch.read_batch(payload)
        if k % 97 == 5:  # a non-finite value in one row
            rows = b.rows().copy()
            rows["v"][int(rng.integers(b.n)), 0] = np.nan
            payload = _payload(b, rows, payload)
        elif k % 89 == 3:  # an undeclared sensor: its rows are refused, the others fused
            obs, _ = obsbatch.decode(payload)
            obs[0].sensor = "nobody-1"
            payload = obsbatch.encode(obs)
        mixed.append((t, key, payload))
    node = [(mixed[k + 2][0], f"lvm/@v1/{site.name}/obsnode/h-1", obsnode.join([p for _, _, p in mixed[k : k + 3]])[0])
            for k in range(0, len(mixed) - 2, 3)]
    for stream in (mixed, node):
        for targets in (None, {"A"}):
            ref_bus, ref_counts, _ = _fused(site, stream, False, targets)
            bus, counts, loop = _fused(site, stream, True, targets)
            assert bus.out == ref_bus.out and bus.said == ref_bus.said and counts == ref_counts
            assert counts["bad_samples"] > 0 and counts["unknown_sensor"] > 0
            assert any("row" in dict(f).get("error", "") for _, _, f in bus.said)  # the refused row, named
            assert loop.counters["columnar_observations"] > 0
    assert all(len(obsnode.split(p)) == 3 for _, _, p in node)



def test_a_failing_columnar_check_falls_back_to_the_row_path_for_good(workshop, monkeypatch):
    """A bug in the compiled check (here: it raises) is said once; every batch is then fused row by
    row, and the points are those of the row path."""
    site, samples = workshop
    ref_bus, ref_counts, _ = _fused(site, samples, columnar=False)

    def broken(batch):
        raise RuntimeError("simulated compiler failure")

    monkeypatch.setattr(obscolumns, "columns", broken)
    bus, counts, loop = _fused(site, samples, columnar=True)
    assert loop.columnar is False and loop.counters["columnar_failed"] == 1
    assert bus.out == ref_bus.out and counts == {**ref_counts, "columnar_failed": 1}


def test_a_site_without_dynamic_targets_decodes_rows_only_once():
    """No track can start: the columns would be checked and then decoded anyway, so they are not."""
    doc = tomllib.loads((GOLDEN / "workshop" / "site.toml").read_text())
    doc.setdefault("fusion", {})["mode"] = "epoch"
    loop = FusionLoop(parse_site(doc, "workshop.toml"), _Bus(), warm_up=False)
    assert loop.columnar is False
