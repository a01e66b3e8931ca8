"""The wire contract: lvm.obs/1 and lvm.point/1 round trips, clear errors on bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lvmd.errors import SiteError, WireError
from lvmd.model import FusedPoint, Observation
from lvmd.site import load_site, parse_site
from lvmd.tables import dump_site_toml
from tests.support.examples import DESIGN_EXAMPLE


def test_design_example_round_trip():
    o = Observation.from_dict(DESIGN_EXAMPLE)
    assert o.vector().tolist() == [3.21040, 0.52360, 0.10000]
    assert json.loads(o.to_json()) == DESIGN_EXAMPLE


@pytest.mark.parametrize("change, field", [
    ({"schema": "lvm.obs/2"}, "schema"),
    ({"kind": "sideways"}, "kind"),
    ({"d": "far"}, "d"),
    ({"d": -1.0}, "d"),
    ({"cov": [[1, 0], [0, 1]]}, "cov"),
    ({"cov": [[1, 2, 0], [2, 1, 0], [0, 0, 1]]}, "cov"),       # not positive definite
    ({"t_ns": 1.5}, "t_ns"),
    ({"sensor": ""}, "sensor"),
    ({"flags": "x"}, "flags"),
])
def test_bad_observation_names_the_field(change, field):
    with pytest.raises(WireError) as e:
        Observation.from_dict({**DESIGN_EXAMPLE, **change})
    assert e.value.field == field


def test_missing_field_and_bad_json():
    d = dict(DESIGN_EXAMPLE)
    del d["theta"]
    with pytest.raises(WireError, match="theta"):
        Observation.from_dict(d)
    with pytest.raises(WireError, match="not valid JSON"):
        Observation.from_json(b"{nope")
    with pytest.raises(WireError, match="larger than"):
        Observation.from_json(b" " * 70000)


def test_point_round_trip():
    p = FusedPoint("lab", "V", 5, np.array([1.0, 2.0, 3.0]), np.eye(3) * 1e-6, "cooperative", ["a"], 5, 2,
                   1.0, 0.7, 3, "accepted")
    q = FusedPoint.from_json(p.to_json())
    assert q.x.tolist() == [1.0, 2.0, 3.0] and q.verdict == "accepted"
    assert p.expanded_uncertainty() == pytest.approx(2 * np.sqrt(3e-6))


MINIMAL = {"site": {"name": "lab"}, "sensor": [{"id": "s1", "kind": "distance", "position": [0, 0, 3],
                                                "sigma": {"d": 0.003}}]}


def test_site_defaults():
    s = parse_site(MINIMAL)
    assert s.epoch_window_s == 0.005 and s.zenoh.listen == ["tcp/127.0.0.1:7447"]
    assert s.sensors["s1"].system == "s1"


@pytest.mark.parametrize("mutate, key", [
    (lambda d: d["sensor"][0].update(position=[0, 0]), "sensor[0] (id='s1').position"),
    (lambda d: d["sensor"][0].update(kind="laser"), "sensor[0] (id='s1').kind"),
    (lambda d: d["sensor"][0].update(sigma={}), "sensor[0] (id='s1').sigma.d"),
    (lambda d: d["site"].update(name="a/b"), "site.name"),
    (lambda d: d["site"].update(epoch_window_s=-1), "site.epoch_window_s"),
    (lambda d: d.update(zenoh={"mode": "mesh"}), "zenoh.mode"),
    (lambda d: d.update(probe=[{"id": "p", "targets": ["A"], "tip": "V", "d_AB": 1, "d_AV": 1}]),
     "probe[0] (id='p').targets"),
    (lambda d: d.update(device=[{"id": "x", "driver": "cricket"}]), "device[0] (id='x').transport"),
])
def test_bad_site_names_the_key(mutate, key):
    doc = json.loads(json.dumps(MINIMAL))
    mutate(doc)
    with pytest.raises(SiteError) as e:
        parse_site(doc, "s.toml")
    assert e.value.key == key and str(e.value).startswith("s.toml: ")


def test_site_file_errors(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[site\nname=1")
    with pytest.raises(SiteError, match="bad.toml: \\(toml\\)"):
        load_site(p)
    with pytest.raises(SiteError, match="cannot read"):
        load_site(tmp_path / "missing.toml")


def test_site_toml_writer_round_trips(tmp_path):
    doc = {**MINIMAL, "probe": [{"id": "p", "targets": ["A", "B"], "tip": "V", "d_AB": 0.45, "d_AV": 0.54}],
           "zenoh": {"mode": "peer", "listen": ["tcp/127.0.0.1:1"], "connect": []}}
    doc["sensor"][0]["ultrasound"] = {"beacon_id": "1:2:3:4:5:6:7:8", "T_C": 21.0}
    p = tmp_path / "s.toml"
    p.write_text(dump_site_toml(doc, "header"))
    site = load_site(p)
    assert site.document == doc


def test_wire_json_is_strict_and_keeps_what_json_allows():
    """lvmd.model.dumps (orjson): no NaN tokens, numpy values as numbers, and an integer beyond
    64 bits (a device's raw counter) kept exactly through the json.dumps fallback."""
    import math

    import numpy as np

    from lvmd.model import dumps
    assert dumps({"a": math.nan, "b": [math.inf, 1e-05]}) == '{"a":null,"b":[null,0.00001]}'
    assert json.loads(dumps({"x": np.array([0.1, 2.0]), "n": np.int64(3)})) == {"x": [0.1, 2.0], "n": 3}
    assert json.loads(dumps({"raw": 2**64 + 1})) == {"raw": 2**64 + 1}
