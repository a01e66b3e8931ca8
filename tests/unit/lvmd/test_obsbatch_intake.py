"""The fusion loop's intake of lvm.obsbatch/1 (issue 13 items 1 and 5): a batch never hides a gap,
a bad batch is refused and counted while the stream goes on, and a node publishing both encodings
("both") is not fused twice."""

from __future__ import annotations

import copy

import numpy as np

from lvmd import obsbatch
from lvmd.fusion_loop import FusionLoop
from lvmd.intake import cheap_reject
from lvmd.model import Observation
from lvmd.obsfeed import decode_sample
from lvmd.sequence import GapTracker, stream_name
from lvmd.site import parse_site

SITE = {"site": {"name": "lab"},
        "sensor": [{"id": f"s{i}", "kind": "distance", "position": p, "sigma": {"d": 0.01}}
                   for i, p in enumerate([[0, 0, 3.0], [4, 0, 3.0], [0, 4, 3.0], [4, 4, 3.0]])]}
KEY = "lvm/@v1/lab/obsbatch/dev"
T0 = 10**18


class Bus:
    def __init__(self):
        self.said = []

    def diag(self, scope, event, **f):
        self.said.append((event, f))

    def put(self, key, payload):
        pass

    class keys:
        @staticmethod
        def point(t):
            return f"p/{t}"


def _obs(sensor: str, seq: int, target: str = "A") -> Observation:
    return Observation(site="lab", sensor=sensor, target=target, t_ns=T0 + seq * 1000, seq=seq, kind="distance",
                       values={"d": 3.5}, cov=np.array([[1e-4]]), raw={"n": seq}, t_host_ns=T0)


def _loop():
    bus = Bus()
    loop = FusionLoop(parse_site(copy.deepcopy(SITE), "lab.toml"), bus, now_ns=lambda: T0)
    return loop, bus


def test_gaps_inside_and_across_batches_are_reported_exactly():
    loop, bus = _loop()
    loop.ingest(KEY, obsbatch.encode([_obs("s0", s) for s in (1, 2, 4)]))        # 3 missing inside
    loop.ingest(KEY, obsbatch.encode([_obs("s0", s) for s in (8, 9)]))           # 5, 6, 7 missing across
    loop.ingest(KEY, obsbatch.encode([_obs("s0", 10), _obs("s1", 1), _obs("s1", 3)]))  # two streams
    loop.gaps.flush()
    summary = loop.gaps.summary()
    assert summary["s0:A"]["missing"] == 4 and summary["s0:A"]["received"] == 6
    assert summary["s1:A"]["missing"] == 1
    assert sum(f["missing"] for e, f in bus.said if e == "seq_gap") == 5
    assert loop.counters["batches"] == 3 and loop.counters["observations"] == 8


def test_a_partition_skips_other_targets_batches_but_still_sees_their_gaps(monkeypatch):
    bus = Bus()
    loop = FusionLoop(parse_site(copy.deepcopy(SITE), "lab.toml"), bus, now_ns=lambda: T0, targets={"A"})
    decoded = []
    real = obsbatch.decode_batch
    monkeypatch.setattr(obsbatch, "decode_batch", lambda b: decoded.append(b.n) or real(b))
    loop.ingest(KEY, obsbatch.encode([_obs("s0", s, "B") for s in (1, 2, 5)]))  # B's only: 3, 4 missing
    loop.ingest(KEY, obsbatch.encode([_obs("s1", 1, None), _obs("s1", 3, None)]))  # unlabelled: not A's
    loop.ingest(KEY, obsbatch.encode([_obs("s0", 1, "A"), _obs("s0", 6, "B")]))  # A's among them: decoded
    loop.gaps.flush()
    summary = loop.gaps.summary()
    assert decoded == [2], "only the batch naming A is decoded"
    assert summary["s0:B"]["missing"] == 2 and summary["s0:B"]["received"] == 4
    assert summary["s1"]["missing"] == 1
    assert loop.counters["other_partition"] == 3 + 2 + 1 and loop.counters["observations"] == 1
    assert loop.counters["batches"] == 3
    assert loop.status()["partition"] == ["A"]


def test_a_partition_accounts_interleaved_streams_of_others_batches_row_by_row():
    """Another partition's batch whose rows alternate between streams, repeat or jump: the same
    summary as a tracker that saw each row (`_other_partition` accounts runs in one call)."""
    loop = FusionLoop(parse_site(copy.deepcopy(SITE), "lab.toml"), Bus(), now_ns=lambda: T0, targets={"A"})
    rows = [("s0", 1, "B"), ("s0", 2, "B"), ("s1", 1, "B"), ("s0", 3, "B"), ("s0", 3, "B"), ("s0", 7, "B"),
            ("s1", 2, None), ("s1", 3, None), ("s0", 8, "B"), ("s0", 2, "B"), ("s0", 3, "B")]
    loop.ingest(KEY, obsbatch.encode([_obs(s, q, t) for s, q, t in rows]))
    reference = GapTracker()
    for s, q, t in rows:
        reference.see(stream_name(s, t), q)
    assert loop.gaps.summary() == reference.summary() and loop.gaps.totals == reference.totals
    assert loop.counters["other_partition"] == len(rows) and loop.counters["observations"] == 0


def test_a_bad_batch_is_counted_reported_and_the_stream_goes_on():
    loop, bus = _loop()
    loop.ingest(KEY, obsbatch.encode([_obs("s0", 1), _obs("s0", 2)]))
    truncated = obsbatch.encode([_obs("s0", 3), _obs("s0", 4)])[:-3]
    assert loop.ingest(KEY, truncated) == [] and loop.counters["bad_batches"] == 1
    loop.ingest(KEY, obsbatch.encode([_obs("s0", 5)]))
    loop.reports.flush()
    loop.gaps.flush()
    assert loop.counters["observations"] == 3
    assert loop.gaps.summary()["s0:A"]["missing"] == 2  # the refused batch's two are a gap, not hidden
    errors = [f["error"] for e, f in bus.said if e == "rejected_input"]
    assert any("truncated" in e and KEY in e for e in errors)


def test_a_bad_row_is_counted_and_its_neighbours_fused():
    loop, bus = _loop()
    p = obsbatch.encode([_obs("s0", 1), _obs("s0", 2), _obs("s0", 3)])
    b = obsbatch.read_batch(p)
    rows = b.rows().copy()
    rows["cov"][1, 0, 0] = -1.0
    loop.ingest(KEY, p[: len(p) - len(b.body)] + rows.tobytes())
    loop.reports.flush()
    assert loop.counters["bad_samples"] == 1 and loop.counters["observations"] == 2
    assert any("row 1" in f["error"] and "positive definite" in f["error"] for e, f in bus.said)


def test_json_copies_of_batched_observations_are_skipped_by_fusion_subscribers(tmp_path):
    """obs_wire "both": a real zenoh session on loopback; the copies carry lvmd.bus.COPY, a fusion
    subscription (skip_copies) never sees them, a plain lvm.obs/1 subscriber sees every one; an
    ObservationFeed reads obs/* once a JSON-only publisher says it publishes (lvmd.plainobs)."""
    import time

    from lvmd.bus import COPY
    from lvmd.bus import Bus as ZBus
    from lvmd.obsfeed import ObservationFeed
    from lvmd.site import ZenohSettings
    from tests.support.procs import free_port

    bus = ZBus("lab", ZenohSettings(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    try:
        plain, fused, fed = [], [], []
        subs = [bus.subscribe(bus.keys.obs("*"), lambda k, p: plain.append(p)),
                bus.subscribe(bus.keys.obs("*"), lambda k, p: fused.append(p), skip_copies=True),
                ObservationFeed(bus, fed.extend)]
        plain_reader = subs[2]._subs[2]
        assert not plain_reader.subscribed  # no publisher of lvm.obs/1 alone: it holds no subscription
        token = bus.announce_plain("json-only")
        t_end = time.monotonic() + 5
        while not plain_reader.subscribed:
            assert time.monotonic() < t_end
            time.sleep(0.01)
        time.sleep(0.2)  # the subscription is declared on the session
        obs = [_obs("s0", 1), _obs("s0", 2)]
        bus.put(bus.keys.obsbatch("dev"), obsbatch.encode(obs, "dev"))
        for o in obs:
            bus.put(bus.keys.obs("s0"), o.to_json(), COPY)
        bus.put(bus.keys.obs("s1"), _obs("s1", 1).to_json())  # a JSON-only publisher
        # each subscription has its own callback: wait for all three (the fusion one could lag the
        # others, and the test then failed with nothing in `fused` yet)
        t_end = time.monotonic() + 5
        while len(plain) < 3 or len(fed) < 3 or len(fused) + subs[1].copies_skipped < 3:
            assert time.monotonic() < t_end, (len(plain), len(fed), len(fused), subs[1].copies_skipped)
            time.sleep(0.01)
        assert len(fused) == 1 and subs[1].copies_skipped == 2
        assert sorted((o.sensor, o.seq) for o in fed) == [("s0", 1), ("s0", 2), ("s1", 1)]
        token.undeclare()
        t_end = time.monotonic() + 5
        while plain_reader.subscribed:  # the last such publisher gone: the subscription goes too
            assert time.monotonic() < t_end
            time.sleep(0.01)
        for s in subs:
            s.undeclare()
    finally:
        bus.close()


def test_the_receive_thread_sheds_what_cannot_be_a_batch():
    assert cheap_reject(b"", batch=True) == "empty sample"
    assert "LVMB" in cheap_reject(b'{"schema": "lvm.obs/1"}', batch=True)
    assert "larger than" in cheap_reject(b"LVMB" + b"\0" * obsbatch.MAX_BATCH_BYTES, batch=True)
    assert cheap_reject(obsbatch.encode([_obs("s0", 1)]), batch=True) is None


def test_decode_sample_reads_either_encoding_and_locates_errors():
    o = _obs("s0", 7)
    assert decode_sample("lvm/@v1/lab/obs/s0", o.to_json().encode())[0][0].to_json() == o.to_json()
    assert decode_sample(KEY, obsbatch.encode([o]))[0][0].to_json() == o.to_json()
    obs, bad = decode_sample(KEY, b"LVMB")
    assert obs == [] and KEY in str(bad[0])


def test_a_device_batcher_publishes_by_count_and_by_age_in_order():
    import time

    from lvmd.batching import DeviceBatcher, Flusher

    out = []
    flusher = Flusher()
    try:
        b = DeviceBatcher("dev", lambda payload, held: out.append(obsbatch.decode(payload)[0]), flusher,
                          max_rows=4, max_age_s=0.002)
        for s in range(1, 11):
            b.add(_obs("s0", s))
        assert [len(x) for x in out] == [4, 4]  # full batches go at once, from the adding thread
        t_end = time.monotonic() + 2.0
        while len(out) < 3:  # the last two by age, from the flusher's thread
            assert time.monotonic() < t_end, "held observations were never published"
            time.sleep(0.001)
        assert [o.seq for x in out for o in x] == list(range(1, 11))
        assert (b.batches, b.rows) == (3, 10)
    finally:
        flusher.stop()
