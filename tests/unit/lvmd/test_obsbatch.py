"""lvm.obsbatch/1 (issue 13 item 1): every field of lvm.obs/1 round-trips through a batch; a
truncated, oversized or inconsistent batch is refused with a clear error; bad rows cost themselves."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lvmd import obsbatch
from lvmd.errors import WireError
from lvmd.model import KIND_COMPONENTS, Observation
from tests.support.examples import DESIGN_EXAMPLE

ids = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=20)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
raw_value = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**63 - 1), st.integers(2**63, 2**70), finite, ids,
    st.lists(st.integers(0, 9), max_size=3), st.dictionaries(st.sampled_from("ab"), st.integers(0, 5), max_size=2),
)


@st.composite
def observations(draw, raw_keys=None):
    kind = draw(st.sampled_from(sorted(KIND_COMPONENTS)))
    comps = KIND_COMPONENTS[kind]
    k = len(comps)
    values = {c: draw(finite) for c in comps}
    if comps[0] == "d":
        values["d"] = draw(st.floats(1e-6, 1e4))
    a = np.array(draw(st.lists(st.lists(st.floats(-1, 1), min_size=k, max_size=k), min_size=k, max_size=k)))
    cov = a @ a.T + np.eye(k) * draw(st.floats(1e-3, 1.0))  # positive definite
    keys = raw_keys if raw_keys is not None else draw(st.lists(ids, max_size=4, unique=True))
    raw = {key: draw(raw_value) for key in keys}
    t_device = draw(st.one_of(st.none(), st.integers(-(2**62), 2**62), st.floats(-1e18, 1e18)))
    return Observation(
        site="lab", sensor=draw(ids), target=draw(st.one_of(st.none(), ids)), t_ns=draw(st.integers(0, 2**63 - 1)),
        seq=draw(st.integers(-(2**63), 2**63 - 1)), kind=kind, values=values, cov=cov, raw=raw, t_device=t_device,
        t_host_ns=draw(st.one_of(st.none(), st.integers(-(2**63), 2**63 - 1))),
        flags=draw(st.lists(ids, max_size=3)),
    )


@st.composite
def batches(draw):
    keys = draw(st.one_of(st.none(), st.lists(ids, max_size=4, unique=True)))  # None: rows differ in keys
    return draw(st.lists(observations(keys), min_size=1, max_size=12))


def same(a: Observation, b: Observation) -> None:
    """Field by field, types included (an int stays an int: record/replay compares bytes)."""
    assert a.to_json() == b.to_json()
    for f in ("t_ns", "seq", "t_device", "t_host_ns"):
        assert type(getattr(a, f)) is type(getattr(b, f)), f
    assert np.array_equal(np.asarray(a.cov), b.cov) and b.cov.shape == (len(a.components),) * 2


@settings(max_examples=300, deadline=None)
@given(batches())
def test_every_field_round_trips(obs):
    back, bad = obsbatch.decode(obsbatch.encode(obs, "dev-1"))
    assert bad == []
    assert len(back) == len(obs)
    for a, b in zip(obs, back):
        same(a, b)  # integers beyond int64 in raw travel as JSON values, exactly


def test_the_design_example_through_a_batch():
    o = Observation.from_dict(DESIGN_EXAMPLE)
    (back,), bad = obsbatch.decode(obsbatch.encode([o, o][:1]))
    assert bad == [] and json.loads(back.to_json()) == DESIGN_EXAMPLE


def _obs(i: int = 0, **kw) -> Observation:
    d = dict(site="lab", sensor="lt-1", target="P1", t_ns=10**18 + i, seq=i + 1, kind="hybrid",
             values={"d": 5.0, "theta": 0.1, "phi": 0.2}, cov=np.diag([1e-10, 1e-8, 1e-8]),
             raw={"status": 0, "d_m": 5.0, "mode": "ADM"}, t_device=None, t_host_ns=10**18 + i, flags=[])
    d.update(kw)
    return Observation(**d)


def test_raw_columns_are_typed_and_the_batch_is_compact():
    obs = [_obs(i) for i in range(50)]
    p = obsbatch.encode(obs)
    b = obsbatch.read_batch(p)
    assert b.raw_cols == ((("status",), "i"), (("d_m",), "f"), (("mode",), "s"))
    assert len(p) < sum(len(o.to_json()) for o in obs)  # 0.56 of the JSON here (docs/wire-format.md)
    rows = b.rows()  # the columnar view reads the same numbers
    assert rows["seq"].tolist() == list(range(1, 51)) and rows["v"][:, 0].tolist() == [5.0] * 50


def _with_header(p: bytes, change) -> bytes:
    _, _, h, n = obsbatch.PREAMBLE.unpack_from(p)
    header = json.loads(p[16:16 + h])
    change(header)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    return obsbatch.PREAMBLE.pack(obsbatch.MAGIC, 1, len(text), n) + text + p[16 + h:]


GOOD = obsbatch.encode([_obs(i) for i in range(3)])


@pytest.mark.parametrize("payload, says", [
    (b"", "truncated"),
    (GOOD[:10], "truncated"),
    (GOOD[:40], "truncated inside the header"),
    (GOOD[:-5], "(truncated)"),
    (GOOD + b"\0" * 8, "bytes of rows"),
    (b"LVMX" + GOOD[4:], "magic"),
    (GOOD[:4] + b"\x02" + GOOD[5:], "format version 2"),
    (GOOD[:12] + struct.pack("<I", 0) + GOOD[16:], "0 observations"),
    (GOOD[:12] + struct.pack("<I", 10**6) + GOOD[16:], "observations, expected 1..4096"),
    (_with_header(GOOD, lambda h: h.update(schema="lvm.obsbatch/9")), "schema"),
    (_with_header(GOOD, lambda h: h.update(sensors=[])), "outside its table"),
    (_with_header(GOOD, lambda h: h.update(targets=[])), "outside its table"),
    (_with_header(GOOD, lambda h: h.update(strings=[])), "outside its table"),
    (_with_header(GOOD, lambda h: h.update(raw=[["status", "q"]])), "codes"),
    (_with_header(GOOD, lambda h: h.update(kinds=["distance"])), "kinds"),
    (_with_header(GOOD, lambda h: h.update(sensors=[""])), "non-empty"),
])
def test_a_bad_batch_is_refused_whole_with_its_reason(payload, says):
    with pytest.raises(WireError) as e:
        obsbatch.decode(payload)
    assert says in str(e.value)


def test_an_oversized_batch_is_refused_before_it_is_read():
    with pytest.raises(WireError, match="larger than"):
        obsbatch.decode(GOOD, max_bytes=len(GOOD) - 1)
    with pytest.raises(ValueError, match="1..4096"):
        obsbatch.encode([_obs(i) for i in range(obsbatch.MAX_BATCH_ROWS + 1)])


def _poke(p: bytes, row: int, field: str, value) -> bytes:
    b = obsbatch.read_batch(p)
    rows = b.rows().copy()
    rows[field][row] = value
    return p[: len(p) - len(b.body)] + rows.tobytes()


@pytest.mark.parametrize("field, value, name", [
    ("v", [-1.0, 0.1, 0.2], "d"),
    ("v", [np.nan, 0.1, 0.2], "d"),
    ("cov", [[1, 2, 0], [2, 1, 0], [0, 0, 1]], "cov"),
    ("cov", [[1, 0, 0], [0.5, 1, 0], [0, 0, 1]], "cov"),
    ("cov", [[np.inf, 0, 0], [0, 1, 0], [0, 0, 1]], "cov"),
    ("t_ns", -5, "t_ns"),
])
def test_a_bad_row_costs_that_row_only(field, value, name):
    obs, bad = obsbatch.decode(_poke(GOOD, 1, field, value))
    assert [o.seq for o in obs] == [1, 3]
    assert [(row, e.field) for row, e in bad] == [(1, name)]


def test_headers_with_per_row_values_are_read_but_not_cached():
    """A header that repeats is parsed once; one holding per-row values (`raw_values`: a JSON raw
    column, `raw_rows`: rows of different shapes) is new in every batch and is not kept, so it
    neither pushes the repeating ones out nor keeps its lists alive (lvmd.heap)."""
    plain = [obsbatch.encode([_obs(i)]) for i in range(3)]
    per_row = [obsbatch.encode([_obs(i, raw={"blob": [i, i + 1]})]) for i in range(3)]
    mixed = [obsbatch.encode([_obs(i), _obs(i + 1, raw={"other": i})]) for i in range(3)]
    headers = [obsbatch.read_batch(p).header for p in plain]
    assert headers[0] is headers[1] is headers[2]
    for payloads, key in ((per_row, "raw_values"), (mixed, "raw_rows")):
        before = obsbatch._cached_header.cache_info()
        batches = [obsbatch.read_batch(p) for p in payloads]
        after = obsbatch._cached_header.cache_info()
        assert all(key in b.header for b in batches)
        assert (after.hits, after.misses) == (before.hits, before.misses), f"a {key} header went through the cache"
    assert [o.raw for p in per_row for o in obsbatch.decode(p)[0]] == [{"blob": [i, i + 1]} for i in range(3)]
    assert [o.raw for p in mixed for o in obsbatch.decode(p)[0]] == [
        r for i in range(3) for r in ({"status": 0, "d_m": 5.0, "mode": "ADM"}, {"other": i})]


def test_the_json_decode_helper_gives_lvm_obs_1_lines():
    obs = [_obs(i, target=None if i else "P1") for i in range(3)]
    lines = obsbatch.to_obs_json_lines(obsbatch.encode(obs))
    assert lines == [o.to_json() for o in obs]
    assert [Observation.from_json(x).seq for x in lines] == [1, 2, 3]


def test_nested_raw_objects_travel_as_typed_columns():
    """emScon's raw is {"emscon": {...}, "device": ...}: flattened to columns, the header the same
    batch after batch (so a receiver parses it once), and nested again on decoding."""
    def tracker(i):
        return _obs(i, raw={"emscon": {"dVal1": 0.1 * i, "status": 0, "mode": "ADM"}, "device": "lt-1"})
    p1, p2 = obsbatch.encode([tracker(1), tracker(2)]), obsbatch.encode([tracker(3), tracker(4)])
    b = obsbatch.read_batch(p1)
    assert b.raw_cols == ((("emscon", "dVal1"), "f"), (("emscon", "status"), "i"), (("emscon", "mode"), "s"),
                          (("device",), "s"))
    assert p1[:16 + len(json.dumps(b.header))] [:40] == p2[:40] and "raw_values" not in b.header
    assert obsbatch.read_batch(p2).header is b.header  # parsed once, then cached
    (o,), _ = obsbatch.decode(obsbatch.encode([tracker(5)]))
    assert o.raw == {"emscon": {"dVal1": 0.5, "status": 0, "mode": "ADM"}, "device": "lt-1"}
    assert list(o.raw) == ["emscon", "device"] and list(o.raw["emscon"]) == ["dVal1", "status", "mode"]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(KIND_COMPONENTS)),
       st.lists(st.floats(-2, 2), min_size=9, max_size=9), st.floats(-1.0, 10.0), st.booleans())
def test_a_row_is_refused_exactly_when_lvm_obs_1_refuses_it(kind, cov9, d, symmetric):
    """The batch decoder's own checks against Observation.from_dict, on any covariance and distance."""
    k = len(KIND_COMPONENTS[kind])
    m = np.array(cov9).reshape(3, 3)[:k, :k]
    if symmetric:
        m = (m + m.T) / 2
    o = _obs(0, kind=kind, values={c: (d if c == "d" else 0.1) for c in KIND_COMPONENTS[kind]}, cov=m)
    try:
        Observation.from_json(o.to_json())
        json_refuses = None
    except WireError as e:
        json_refuses = e.field
    obs, bad = obsbatch.decode(obsbatch.encode([o]))
    assert (bad[0][1].field if bad else None) == json_refuses
    assert len(obs) == (0 if bad else 1)
