"""lvm.obsnode/1 (lvmd.obsnode): a node's batches in one sample, round trip, refusals, and what the
fusion loop, lvmd.obsfeed and the node's flusher do with it (obs_wire = "node")."""

from __future__ import annotations

import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lvmd import obsbatch, obsnode
from lvmd.batching import DeviceBatcher, Flusher
from lvmd.errors import WireError
from lvmd.intake import cheap_reject
from lvmd.obsfeed import decode_sample
from tests.unit.lvmd.test_obsbatch_intake import _loop, _obs

NODE_KEY = "lvm/@v1/lab/obsnode/host-1"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=40))
def test_parts_round_trip_in_order(parts):
    samples = obsnode.join(parts)
    assert len(samples) == (1 if parts else 0)
    assert [p for s in samples for p in obsnode.split(s)] == parts


def test_many_parts_go_in_several_samples_of_at_most_max_parts():
    parts = [bytes([i % 256]) * (i % 7) for i in range(obsnode.MAX_PARTS * 2 + 5)]
    samples = obsnode.join(parts)
    split = [obsnode.split(s) for s in samples]
    assert [len(x) for x in split] == [obsnode.MAX_PARTS, obsnode.MAX_PARTS, 5]
    assert [p for x in split for p in x] == parts


def test_a_truncated_foreign_or_padded_sample_is_refused_whole():
    good = obsnode.join([b"abc", b"", b"defgh"])[0]
    for cut in range(len(good)):  # every prefix
        with pytest.raises(WireError):
            obsnode.split(good[:cut])
    with pytest.raises(WireError, match="bytes after the last"):
        obsnode.split(good + b"x")
    with pytest.raises(WireError, match="lvm.obsnode/1"):
        obsnode.split(b"LVMB" + good[4:])
    with pytest.raises(WireError, match="version 2"):
        obsnode.split(good[:4] + bytes([2]) + good[5:])
    with pytest.raises(WireError, match="more than"):
        obsnode.split(b"LVMN" + b"\0" * obsnode.MAX_NODE_BYTES)


def test_the_receive_thread_sheds_what_cannot_be_a_node_sample():
    assert cheap_reject(b"", node=True) == "empty sample"
    assert "lvm.obsnode/1" in cheap_reject(obsbatch.encode([_obs("s0", 1)]), node=True)
    assert "larger than" in cheap_reject(b"LVMN" + b"\0" * obsnode.MAX_NODE_BYTES, node=True)
    assert cheap_reject(obsnode.join([obsbatch.encode([_obs("s0", 1)])])[0], node=True) is None


def test_fusion_reads_every_part_a_bad_one_alone_is_refused_and_gaps_are_exact():
    loop, bus = _loop()
    loop.ingest(NODE_KEY, obsnode.join([obsbatch.encode([_obs("s0", 1), _obs("s0", 2)]),
                                        obsbatch.encode([_obs("s1", 1)])])[0])
    parts = [
        obsbatch.encode([_obs("s1", 2), _obs("s1", 3)])[:-3],  # truncated: refused, its two a gap
        obsbatch.encode([_obs("s0", 4), _obs("s1", 4)]),  # s0: 3 was never sent
    ]
    loop.ingest(NODE_KEY, obsnode.join(parts)[0])
    loop.ingest(NODE_KEY, obsnode.join([obsbatch.encode([_obs("s0", 5)])])[0][:-1])  # a cut node sample
    loop.ingest(NODE_KEY, obsnode.join([obsbatch.encode([_obs("s0", 6), _obs("s1", 5)])])[0])
    loop.reports.flush()
    loop.gaps.flush()
    s = loop.gaps.summary()
    assert loop.counters["observations"] == 3 + 2 + 2
    assert loop.counters["bad_batches"] == 2 and loop.counters["node_samples"] == 3
    assert s["s0:A"]["missing"] == 2  # 3 (in no sample) and 5 (in the refused node sample)
    assert s["s1:A"]["missing"] == 2  # 2 and 3, in the refused part
    errors = [f["error"] for e, f in bus.said if e == "rejected_input"]
    assert any(f"{NODE_KEY} part 0" in e and "truncated" in e for e in errors)
    # (the cut node sample's report is aggregated with that one: same key, same second; lvmd.intake)
    loop2, bus2 = _loop()
    loop2.ingest(NODE_KEY, obsnode.join([obsbatch.encode([_obs("s0", 5)])])[0][:-1])
    loop2.reports.flush()
    errors = [f["error"] for e, f in bus2.said if e == "rejected_input"]
    assert len(errors) == 1 and f"{NODE_KEY}: field '(node)': truncated: part 0 of 1 says" in errors[0]


def test_obsfeed_decodes_a_node_sample_and_locates_a_bad_part():
    good = [_obs("s0", 1), _obs("s1", 1), _obs("s1", 2)]
    sample = obsnode.join([obsbatch.encode(good[:1]), b"LVMB", obsbatch.encode(good[1:])])[0]
    obs, bad = decode_sample(NODE_KEY, sample)
    assert [o.to_json() for o in obs] == [o.to_json() for o in good]
    assert len(bad) == 1 and f"{NODE_KEY} part 1" in str(bad[0])
    obs, bad = decode_sample(NODE_KEY, sample[:-2])
    assert obs == [] and NODE_KEY in str(bad[0])


def test_the_flusher_of_a_node_publishes_every_devices_batch_in_one_call():
    calls: list[list[bytes]] = []
    flusher = Flusher(node_put=calls.append)
    assert flusher.node

    def publish(payload, held):
        flusher.collect(payload)

    try:
        a = DeviceBatcher("a", publish, flusher, max_age_s=0.005)
        b = DeviceBatcher("b", publish, flusher, max_age_s=0.5)  # its own age is long: goes with a's
        t0 = time.monotonic()
        b.add(_obs("s1", 1))
        a.add(_obs("s0", 1))
        a.add(_obs("s0", 2))
        t_end = t0 + 2.0
        while not calls:
            assert time.monotonic() < t_end, "nothing was published"
            time.sleep(0.001)
        assert time.monotonic() - t0 < 0.4, "b's observation waited for its own age, not the node's flush"
        assert len(calls) == 1 and len(calls[0]) == 2
        seqs = sorted((o.sensor, o.seq) for p in calls[0] for o in obsbatch.decode(p)[0])
        assert seqs == [("s0", 1), ("s0", 2), ("s1", 1)]
        a.add(_obs("s0", 3))
        a.flush()  # a device's last flush at stop: collected, sent by the flusher's stop
    finally:
        flusher.stop()
    assert [o.seq for o in obsbatch.decode(calls[-1][0])[0]] == [3]
