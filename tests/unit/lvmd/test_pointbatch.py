"""lvm.pointbatch/1 (issue 13 item 2): every field of lvm.point/1 through a batch, refused batches
and points with clear errors, and a fusion node publishing "json", "batch" or "both" gives a
subscriber the same points."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lvmd import pointbatch
from lvmd.bus import COPY, Keys
from lvmd.errors import WireError
from lvmd.fusion_loop import FusionLoop
from lvmd.model import Check, FusedPoint, Observation
from lvmd.site import parse_site

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
text = st.text(max_size=12)
ids = st.text("abcXYZ019-_:.", min_size=1, max_size=12)  # what lvm.point/1 takes as an id


@st.composite
def points(draw, target="A"):
    solved = draw(st.booleans())
    m = np.array(draw(st.lists(finite, min_size=9, max_size=9))).reshape(3, 3)
    checks = [Check(draw(ids), draw(st.none() | finite), draw(st.none() | finite), draw(st.none() | finite),
                    draw(st.none() | st.integers(0, 99)), draw(st.booleans()), draw(st.lists(ids, max_size=3)),
                    draw(text)) for _ in range(draw(st.integers(0, 3)))]
    return FusedPoint("lab", target, draw(st.integers(0, 2**62)),
                      np.array(draw(st.lists(finite, min_size=3, max_size=3))) if solved else None,
                      m if solved else None, draw(st.sampled_from(["tracked", "cooperative", "competitive"])),
                      draw(st.lists(ids, max_size=4)), draw(st.integers(0, 999)), draw(st.integers(0, 999)),
                      draw(st.none() | finite), draw(st.none() | finite), draw(st.integers(0, 50)),
                      draw(st.sampled_from(["accepted", "rejected", "degraded"])), checks)


@settings(max_examples=150, deadline=None)
@given(st.lists(points(), min_size=1, max_size=8))
def test_every_field_of_every_point_survives_a_batch(pts):
    got, bad = pointbatch.decode(pointbatch.encode(pts))
    assert bad == []
    assert [p.to_dict() for p in got] == [p.to_dict() for p in pts]
    # and a reader of plain dicts sees the lvm.point/1 objects themselves
    assert pointbatch.point_dicts(pointbatch.encode(pts)) == [json.loads(p.to_json()) for p in pts]


def _p(target="A", t=1, verdict="accepted"):
    return FusedPoint("lab", target, t, np.zeros(3), np.eye(3) * 1e-8, "tracked", ["s1"], 1, 2, 0.5, 0.7, 0,
                      verdict, [Check("gate", 0.5, 9.2, 0.001, 2, True)])


def test_a_batch_is_one_targets_and_bounded():
    with pytest.raises(ValueError, match="one target"):
        pointbatch.encode([_p("A"), _p("B")])
    with pytest.raises(ValueError, match="1..256"):
        pointbatch.encode([])


@pytest.mark.parametrize("doc, where", [
    ({"schema": "lvm.point/1", "site": "lab", "target": "A", "points": []}, "schema"),
    ({"schema": "lvm.pointbatch/1", "site": 3, "target": "A", "points": [{}]}, "site"),
    ({"schema": "lvm.pointbatch/1", "site": "lab", "target": "A", "points": []}, "points"),
    ({"schema": "lvm.pointbatch/1", "site": "lab", "target": "A", "points": [{"site": "x"}]}, "points[0]"),
    ([1, 2], "schema"),
])
def test_a_wrong_batch_is_refused_with_where(doc, where):
    with pytest.raises(WireError) as e:
        pointbatch.decode(json.dumps(doc))
    assert e.value.field.startswith(where), str(e.value)


def test_a_bad_point_is_refused_alone_and_named():
    doc = json.loads(pointbatch.encode([_p(t=1), _p(t=2), _p(t=3)]))
    doc["points"][1]["verdict"] = "fine"
    good, bad = pointbatch.decode(json.dumps(doc))
    assert [p.t_ns for p in good] == [1, 3]
    assert len(bad) == 1 and bad[0][0] == 1 and "points[1]" in str(bad[0][1]) and "verdict" in str(bad[0][1])


def test_truncated_and_oversized_batches_are_refused():
    text = pointbatch.encode([_p()])
    with pytest.raises(WireError, match="not valid JSON"):
        pointbatch.decode(text[:-5])
    with pytest.raises(WireError, match="larger than"):
        pointbatch.decode(" " * (pointbatch.MAX_BATCH_BYTES + 1))


class Bus:
    def __init__(self):
        self.keys = Keys("lab")
        self.puts = []

    def put(self, key, payload, attachment=None):
        self.puts.append((key, payload, attachment))

    def diag(self, *a, **k):
        pass


def test_the_publisher_holds_a_steps_points_per_target_and_flushes_by_age_and_count():
    now = [0.0]
    bus = Bus()
    pub = pointbatch.PointPublisher(bus, "batch", clock=lambda: now[0])
    pub.add(_p("A", 1))
    pub.add(_p("B", 2))
    pub.add(_p("A", 3))
    assert bus.puts == [] and not pub.due()
    now[0] += pointbatch.MAX_AGE_S
    assert pub.due()
    pub.flush()
    assert [k for k, _, _ in bus.puts] == ["lvm/@v1/lab/pointbatch/A", "lvm/@v1/lab/pointbatch/B"]
    assert [p.t_ns for p in pointbatch.decode(bus.puts[0][1])[0]] == [1, 3]
    bus.puts.clear()
    for t in range(pointbatch.MAX_POINTS):
        pub.add(_p("A", t))
    assert len(bus.puts) == 1 and len(pointbatch.point_dicts(bus.puts[0][1])) == pointbatch.MAX_POINTS


def test_both_sends_marked_copies_and_json_one_sample_per_point():
    bus = Bus()
    pub = pointbatch.PointPublisher(bus, "both")
    pub.add(_p("A", 1))
    pub.add(_p("A", 2))
    pub.flush()
    assert [(k.split("/")[-2], a) for k, _, a in bus.puts] == [("pointbatch", None), ("point", COPY), ("point", COPY)]
    bus = Bus()
    pub = pointbatch.PointPublisher(bus, "json")
    pub.add(_p("A", 1))
    assert bus.puts[0][0] == "lvm/@v1/lab/point/A" and FusedPoint.from_json(bus.puts[0][1]).t_ns == 1
    with pytest.raises(ValueError, match="point_wire"):
        pointbatch.PointPublisher(bus, "csv")


SITE = {"site": {"name": "lab"},
        "sensor": [{"id": f"s{i}", "kind": "distance", "position": p, "sigma": {"d": 0.001}}
                   for i, p in enumerate([[0, 0, 3.0], [4, 0, 3.0], [0, 4, 3.0], [4, 4, 3.0], [2, 2, 3.5]])]}


def _points_out(wire: str) -> list[dict]:
    """The points a fusion loop publishes for one stream of epochs, read as a subscriber would."""
    doc = copy.deepcopy(SITE)
    doc["zenoh"] = {"point_wire": wire}
    site = parse_site(doc, "lab.toml")
    X = np.array([1.0, 1.5, 0.5])
    t0 = 10**18
    bus = Bus()
    loop = FusionLoop(site, bus, now_ns=lambda: t0, warm_up=False)
    rng = np.random.default_rng(1)
    for k in range(20):
        for i, s in enumerate(site.sensors.values()):
            d = float(np.linalg.norm(X - s.position)) + rng.normal(0, 0.001)
            obs = Observation("lab", s.id, "A", t0 + k * 10**9 + i, k, "distance", {"d": d}, np.array([[1e-6]]))
            loop._publish(loop.place(obs, "k"))
    loop._publish(loop.core.flush_epochs())
    loop._flush_points()
    out = []
    for key, payload, attachment in bus.puts:
        if "/point" not in key or attachment == COPY:
            continue
        out += pointbatch.decode_point_sample(key, payload.encode() if isinstance(payload, str) else payload)
    return out


def test_a_subscriber_sees_the_same_points_whichever_the_wire():
    json_pts = _points_out("json")
    assert len(json_pts) == 20
    assert _points_out("batch") == json_pts == _points_out("both")
