"""lvmd.batch_encoder: a device's encoder makes exactly the bytes of `obsbatch.encode`, through its
fast path for the raw shapes it knows and through `obsbatch.encode` for the rest."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lvmd import obsbatch
from lvmd.batch_encoder import DeviceEncoder, signature
from lvmd.model import Observation
from tests.unit.lvmd.test_obsbatch import finite, ids, observations

#: Values of the types the fast path packs, by type, and some it leaves to obsbatch.encode.
PLAIN = {
    bool: st.booleans(),
    int: st.integers(-(2**63), 2**63 - 1),
    float: finite,
    str: ids,
}
ODD = st.one_of(st.none(), st.integers(2**63, 2**70), st.lists(st.integers(0, 9), max_size=2), st.just({}))


@st.composite
def shapes(draw, depth: int = 0) -> dict:
    """key → a type of PLAIN, or a nested shape (one level down at most)."""
    keys = draw(st.lists(ids, max_size=4, unique=True))
    out = {}
    for k in keys:
        if depth == 0 and draw(st.booleans()) and draw(st.booleans()):
            out[k] = draw(shapes(depth=1).filter(bool))
        else:
            out[k] = draw(st.sampled_from(sorted(PLAIN, key=lambda t: t.__name__)))
    return out


@st.composite
def raw_of(draw, shape: dict) -> dict:
    return {k: draw(raw_of(t)) if isinstance(t, dict) else draw(PLAIN[t]) for k, t in shape.items()}


@st.composite
def device_batches(draw):
    """Batches of one device: rows of one shape, now and then a row that breaks it."""
    shape = draw(shapes())
    template = draw(observations(raw_keys=[]))
    rows = []
    for _ in range(draw(st.integers(1, 6))):
        o = draw(observations(raw_keys=[]))
        raw = draw(raw_of(shape))
        if raw and draw(st.integers(0, 9)) == 0:  # a value of another type, or one the fast path leaves
            raw[draw(st.sampled_from(sorted(raw)))] = draw(st.one_of(ODD, *PLAIN.values()))
        rows.append(replace(o, site=template.site, raw=raw))
    return rows


@pytest.mark.slow  # 400 hypothesis examples (25 s)
@settings(max_examples=400, deadline=None)
@given(st.lists(device_batches(), min_size=1, max_size=4))
def test_the_bytes_are_those_of_obsbatch_encode(batches):
    enc = DeviceEncoder("dev-1")
    for b in batches:
        assert enc.encode(b) == obsbatch.encode(b, "dev-1")
    assert enc.fast + enc.general == len(batches)


def _camera(i: int, **raw) -> Observation:
    return Observation(
        "lab", "cam-1", "A", 10**18 + i, i, "angles", {"theta": 0.1 * i, "phi": -0.2}, np.eye(2) * 1e-6,
        {"u": 100 + i, "v": 200, "size": 2, "slot": 0, "device": "cam-1", **raw}, t_host_ns=10**18 + i,
    )  # fmt: skip


def test_a_devices_usual_batches_take_the_fast_path_and_round_trip():
    enc = DeviceEncoder("cam-1")
    for i in range(1, 20, 3):
        batch = [_camera(i), _camera(i + 1), _camera(i + 2)]
        payload = enc.encode(batch)
        back, bad = obsbatch.decode(payload)
        assert bad == [] and [o.to_json() for o in back] == [o.to_json() for o in batch]
    nested = replace(_camera(1), raw={"emscon": {"dVal1": 1.5, "status": 0}, "device": "t"})
    assert enc.encode([nested]) == obsbatch.encode([nested], "cam-1")
    assert (enc.fast, enc.general) == (8, 0)


def test_what_the_fast_path_does_not_take_goes_to_obsbatch_encode():
    enc = DeviceEncoder("cam-1")
    odd = [
        [_camera(1, extra=None)],  # a null raw value
        [_camera(1, extra=[1, 2])],  # a list
        [_camera(1, extra=2**64)],  # an int beyond int64: a JSON value column
        [_camera(1, extra=np.float64(0.5))],  # a numpy float: obsbatch.encode's isinstance rule
        [_camera(1), _camera(2, size=2.5)],  # rows of different shapes
        [_camera(1, extra={})],  # an empty nested object is a leaf
        [replace(_camera(1), raw={"n": {1: 2.0}})],  # a nested object with a key that is not a string
    ]
    for b in odd:
        assert enc.encode(b) == obsbatch.encode(b, "cam-1")
    assert (enc.fast, enc.general) == (0, len(odd))
    assert signature({"a": 1, "b": {"c": "x"}}) == (("a", int), ("b", (("c", str),)))
    assert signature({"a": None}) is None
