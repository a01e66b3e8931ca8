"""Input hardening (issue 7 item 6): whatever arrives on the bus or in a file gives a clear error,
never another exception; and per-sensor sequence gaps are detected and reported."""

from __future__ import annotations

import copy
import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lvmd.errors import SiteError, WireError
from lvmd.model import FusedPoint, Observation
from lvmd.sequence import GapTracker, SeqStamper, stream_of
from lvmd.site import parse_site
from tests.support.examples import DESIGN_EXAMPLE

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20)


def _mutations(base: dict):
    """The design example with one field replaced, removed or added: close to valid, so the
    fuzzing reaches the field checks and not only the JSON decoder."""
    keys = st.sampled_from(sorted(base) + ["extra"])
    return st.tuples(keys, json_values, st.booleans()).map(
        lambda kv: {**{k: v for k, v in base.items() if not (kv[2] and k == kv[0])},
                    **({} if kv[2] else {kv[0]: kv[1]})})


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=200), json_values.map(json.dumps), _mutations(DESIGN_EXAMPLE).map(json.dumps)))
def test_any_sample_is_an_observation_or_a_wire_error(payload):
    try:
        o = Observation.from_json(payload)
    except WireError:
        return
    assert Observation.from_json(o.to_json()).to_json() == o.to_json()


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.binary(max_size=200), json_values.map(json.dumps)))
def test_any_sample_is_a_point_or_a_wire_error(payload):
    try:
        FusedPoint.from_json(payload)
    except WireError:
        pass


@pytest.mark.parametrize("payload", [b"[" * 60000, b'{"a":' * 10000 + b"1" + b"}" * 10000,
                                     json.dumps({**DESIGN_EXAMPLE, "d": "NaN"}).replace('"NaN"', "NaN").encode(),
                                     json.dumps({**DESIGN_EXAMPLE, "d": 1}).replace(": 1,", ": Infinity,").encode(),
                                     b"\xff\xfe{}", b" " * 70_000])
def test_hostile_samples_are_wire_errors(payload):
    with pytest.raises(WireError):
        Observation.from_json(payload)


SITE = {"site": {"name": "lab"},
        "sensor": [{"id": "s1", "kind": "distance", "position": [0.0, 0.0, 3.0], "sigma": {"d": 0.01}}],
        "device": [{"id": "d1", "driver": "cricket", "transport": "loop://", "target": "A"}]}


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["site", "sensor", "device", "zenoh", "fusion", "diagnostics",
                                           "probe", "sensors"]),
                          st.one_of(st.none(), st.text(max_size=6)), json_values), max_size=3))
def test_any_site_document_is_a_site_or_a_site_error(changes):
    doc = copy.deepcopy(SITE)
    for table, key, value in changes:
        if key is None:
            doc[table] = value
        elif isinstance(doc.get(table), dict):
            doc[table][key] = value
        elif isinstance(doc.get(table), list) and doc[table] and isinstance(doc[table][0], dict):  # first [[table]]
            doc[table][0][key] = value
    try:
        parse_site(doc, "fuzz.toml")
    except SiteError as e:
        assert str(e).startswith("fuzz.toml: ")


def test_fusion_survives_a_sample_its_parser_cannot_read(monkeypatch):
    """A bug in a parser (not a WireError) is counted and reported; the loop goes on."""
    from lvmd.fusion_loop import FusionLoop
    from lvmd.site import parse_site as ps
    site = ps(copy.deepcopy(SITE))
    said = []

    class Bus:
        class keys:
            @staticmethod
            def point(t):
                return f"p/{t}"
        def diag(self, scope, event, **f):
            said.append((event, f))
    loop = FusionLoop(site, Bus())

    def broken(payload):
        raise KeyError("bug")
    monkeypatch.setattr(Observation, "from_json", staticmethod(broken))
    assert loop.ingest("lvm/@v1/lab/obs/s1", b"{}") == []
    loop.reports.flush()                       # reports go out aggregated, at the loop's next flush
    assert loop.counters["bad_samples"] == 1 and said[0][0] == "rejected_input"


class _Obs:
    def __init__(self, sensor, target):
        self.sensor, self.target, self.seq = sensor, target, 0


def test_seq_stamps_count_per_stream():
    st_ = SeqStamper()
    seen = []
    for s, t in [("a", "A"), ("b", "A"), ("a", "A"), ("a", "B"), ("b", "A"), ("c", None)]:
        o = _Obs(s, t)
        st_.stamp(o)
        seen.append((stream_of(o), o.seq))
    assert seen == [("a:A", 1), ("b:A", 1), ("a:A", 2), ("a:B", 1), ("b:A", 2), ("c", 1)]


def test_gap_tracker_reports_gaps_resets_and_duplicates():
    events = []
    now = [0.0]
    g = GapTracker(lambda e, f: events.append((e, f)), clock=lambda: now[0])
    for q in [1, 2, 3, 7]:           # 4, 5, 6 lost
        g.see("a", q)
    assert events[-1][0] == "seq_gap" and events[-1][1]["missing"] == 3
    assert (events[-1][1]["first_missing"], events[-1][1]["last_missing"]) == (4, 6)
    g.see("a", 9)                    # 8 lost, within the report period: held back
    assert len(events) == 1 and g.sensors["a"].missing == 4
    now[0] = 2.0
    g.see("a", 10)                   # the next sample after the period carries it
    assert events[-1][1]["missing"] == 1 and events[-1][1]["missing_total"] == 4
    g.see("a", 10)
    assert g.sensors["a"].duplicates == 1
    g.see("a", 1)                    # the publisher restarted
    assert events[-1][0] == "seq_reset" and g.sensors["a"].resets == 1
    g.see("a", 2)
    g.see("b", 5)                    # a sensor first seen mid-stream is no gap
    assert g.summary()["b"]["missing"] == 0 and g.summary()["a"]["missing"] == 4
    assert g.summary()["a"]["received"] == 9      # 1 2 3 7 9 10 10 1 2


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["a", "b"]), st.integers(0, 12), st.integers(1, 4), st.booleans()),
                max_size=12))
def test_a_run_of_seqs_is_accounted_as_its_samples_one_by_one(runs):
    """`see_run` (a batch of one stream, lvmd.fusion_loop `_other_partition`) reports and counts
    what `see` does for each of its seqs, with gaps, duplicates and restarts between runs."""
    one, many = [], []
    now = [0.0]
    by_one = GapTracker(lambda e, f: one.append((e, f)), clock=lambda: now[0])
    by_run = GapTracker(lambda e, f: many.append((e, f)), clock=lambda: now[0])
    for stream, first, count, later in runs:
        now[0] += 1.5 if later else 0.1  # some runs after the report period, some inside it
        assert by_run.see_run(stream, first, count) == sum([by_one.see(stream, q) for q in range(first, first + count)])
    by_one.flush()
    by_run.flush()
    assert many == one and by_run.summary() == by_one.summary() and by_run.totals == by_one.totals


def test_gap_tracker_flush_reports_what_was_held_back():
    events = []
    g = GapTracker(lambda e, f: events.append(f), clock=lambda: 0.0)
    g.see("a", 1)
    g.see("a", 3)
    g.see("a", 5)                    # held back by the rate limit
    g.flush()
    assert [e["missing"] for e in events] == [1, 1]


def test_bounded_lines_never_hold_an_overlong_line():
    import io

    from lvmd.model import bounded_lines
    text = "a\n" + "x" * 1000 + "\n" + "y" * 50 + "\nlast"
    got = list(bounded_lines(io.StringIO(text), max_bytes=100))
    assert got == [(1, "a\n"), (2, None), (3, "y" * 50 + "\n"), (4, "last")]


def test_fuse_reports_an_overlong_line_and_goes_on(tmp_path):
    import io

    from lvmd.fusion.offline import fuse_stream
    site = parse_site(copy.deepcopy(SITE))
    src = io.StringIO("[" * 70_000 + "\n" + "{}\n")
    out, err = io.StringIO(), io.StringIO()
    bad = fuse_stream(site, src, out, errors=err)
    assert bad == 2 and "line 1: line longer than" in err.getvalue() and "line 2:" in err.getvalue()


def test_sigma_reference_lines_are_checked():
    import io

    from lvmd.diagnostics.sigma_estimate import estimate
    site = parse_site(copy.deepcopy(SITE))
    refs = io.StringIO('{"target": "A", "t_ns": 1, "x": [NaN, 0, 0]}\n' + "[" * 50_000 + "\n"
                       '{"target": ["A"], "t_ns": 1, "x": [0, 0, 0]}\n')
    err = io.StringIO()
    estimate(site, io.StringIO(""), refs, errors=err)
    assert [line.split(":")[0] for line in err.getvalue().splitlines()] == \
        ["reference line 1", "reference line 2", "reference line 3"]


def test_recent_observations_keep_only_their_window():
    """Memory stays at keep_s of observations (pruned as they come, not only when queried)."""
    from lvmd.recent import RecentObservations
    now = [0]
    r = RecentObservations(keep_s=2.0, now_ns=lambda: now[0])
    for i in range(10_000):                       # 1 kHz for 10 s
        r.add(f"k/{i % 7}", i * 1_000_000, f"p{i}")
    assert 2000 <= len(r) <= 2001
    now[0] = 9_999_000_000
    got = r.replies()
    assert got[0][1] == "p7999" and got[-1][1] == "p9999"
    now[0] = 20_000_000_000
    assert r.replies() == [] and len(r) == 0


def test_a_misspelt_table_is_a_site_error_not_an_empty_site():
    doc = copy.deepcopy(SITE)
    doc["sensors"] = doc.pop("sensor")
    with pytest.raises(SiteError, match=r"lab.toml: sensors: unknown table or key; expected one of site, zenoh"):
        parse_site(doc, "lab.toml")
