"""Shedding and aggregated reports of bad input (lvmd.intake, issue 16 §5), on a fake clock."""

from __future__ import annotations

import json

from lvmd.intake import DiagAggregator, Shedder, cheap_reject


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


GOOD = json.dumps({"schema": "lvm.obs/1", "site": "s", "sensor": "a"}).encode()


def test_cheap_reject_refuses_what_cannot_be_an_observation_and_passes_the_rest():
    for bad in (b"", b"   ", b"[" * 100, b'{"schema":"lvm.obs/1"', b"\xff\x00}", b'{"a": 1}', b"x" * 70_000):
        assert cheap_reject(bad), bad[:20]
    assert cheap_reject(GOOD) is None
    assert cheap_reject(b"  " + GOOD + b"\n") is None


def test_reports_are_one_per_key_and_period_plus_a_count():
    clock, out = Clock(), []
    agg = DiagAggregator(lambda ev, f: out.append((ev, f)), 1.0, clock)
    for i in range(10_000):
        agg.note("rejected_input", "k1", error=f"bad {i}")
        if i % 100 == 0:
            agg.note("rejected_input", "k2", error="other key")
    agg.flush()
    assert [(e, f["key"], f["error"]) for e, f in out] == [("rejected_input", "k1", "bad 0"),
                                                          ("rejected_input", "k2", "other key")]
    clock.t += 1.0
    agg.flush()
    summaries = {f["key"]: f for _, f in out[2:]}
    assert summaries["k1"]["count"] == 9_999 and summaries["k1"]["first"] == {"error": "bad 0"}
    assert summaries["k2"]["count"] == 99
    clock.t += 5.0
    agg.flush()
    assert len(out) == 4                       # nothing new: nothing published
    agg.note("rejected_input", "k1", error="again")
    agg.flush()
    assert out[-1][1]["error"] == "again" and agg.published == 5


def test_a_flooding_key_is_quarantined_other_keys_are_not_and_it_is_released():
    clock, out = Clock(), []
    agg = DiagAggregator(lambda ev, f: out.append((ev, f)), 1.0, clock)
    sh = Shedder(agg, quarantine_bad_per_s=100, quarantine_rate_per_s=1000.0, clock=clock)
    admitted = {"flood": 0, "other": 0}
    # one second: 50,000 samples on "flood" (valid-looking ones the parser will reject), 50 on "other"
    for i in range(50_000):
        clock.t += 1e-5 * (i % 2)
        if sh.admit("flood", GOOD):
            admitted["flood"] += 1
            sh.bad("flood")                      # the parser refused it
        if i % 1000 == 0 and sh.admit("other", GOOD):
            admitted["other"] += 1
    assert sh.quarantined == ["flood"]
    assert admitted["other"] == 50
    # before the quarantine: the first 101; after it: ≤ 1000/s of token bucket over ≈ 0.25 s
    assert 101 <= admitted["flood"] <= 101 + 1000 * 0.25 + 1
    assert sh.counters["shed_quarantine"] == 50_000 - admitted["flood"]
    clock.t += 3.0
    sh.release_quiet()
    assert sh.quarantined == [] and sh.admit("flood", GOOD)
    agg.flush()
    events = [e for e, _ in out]
    assert events.count("quarantine") == 1 and "quarantine_lifted" in events
    shed = [f for e, f in out if e == "shed"]            # the first shed sample, then the count of the rest
    assert len(shed) == 2 and shed[1]["count"] == sh.counters["shed_quarantine"] - 1


def test_malformed_samples_are_shed_and_counted_without_quarantining_valid_keys():
    clock = Clock()
    agg = DiagAggregator(lambda ev, f: None, 1.0, clock)
    sh = Shedder(agg, quarantine_bad_per_s=100, clock=clock)
    for _ in range(500):
        assert not sh.admit("k", b"")
    assert sh.counters["shed_malformed"] == 500 and sh.quarantined == ["k"]
    assert sh.admit("j", GOOD)


def test_keys_that_went_quiet_are_forgotten():
    """A peer publishing bad samples to ever new keys must not grow the shedder's tables."""
    clock = Clock()
    sh = Shedder(DiagAggregator(lambda ev, f: None, 1.0, clock), quarantine_bad_per_s=100, clock=clock)
    for k in range(1000):
        sh.admit(f"obs/k{k}", b"")
    assert len(sh._window) == 1000
    clock.t += 3.0
    sh.release_quiet()
    assert not sh._window and not sh._hot
