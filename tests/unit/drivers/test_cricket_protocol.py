"""Cricket v2 listener lines (manual output formats 1–3, `G CF`), the framer, the converter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cricket import (
    ConfigLine,
    CricketDriver,
    CricketParseError,
    CricketReading,
    LineFramer,
    ListenerState,
    parse_line,
    speed_of_sound,
)
from lvmd.model import UNSTAMPED
from lvmd.site import parse_site

MANUAL_V3 = b"VR=2.0,ID=1:5e:3c:3c:a:0:0:ba,SP=MIT-0,DB=14,DR=423,TM=1045,TS=207040"
MANUAL_V1 = b"$Cricket2,ver=3.0,id=45,dist=17,duration=1435,time=1195"
MANUAL_V2 = b"$Cricket2,ver=3.0,space=MIT-0,id=45,dist=11,duration=1435"


def test_manual_format3_line():
    r = parse_line(MANUAL_V3)
    assert isinstance(r, CricketReading)
    assert (r.beacon_id, r.space, r.db, r.tof_us, r.tm, r.ts, r.version, r.fmt) == \
        ("1:5e:3c:3c:a:0:0:ba", "MIT-0", 14, 423, 1045, 207040, "2.0", 3)


def test_manual_legacy_formats():
    r1, r2 = parse_line(MANUAL_V1), parse_line(MANUAL_V2)
    assert (r1.beacon_id, r1.db, r1.tof_us, r1.ts, r1.fmt) == ("45", 17, 1435, 1195, 1)
    assert (r2.beacon_id, r2.space, r2.db, r2.tof_us, r2.fmt) == ("45", "MIT-0", 11, 1435, 2)


def test_db_is_consistent_with_dr():
    # The manual's own example: DR = 423 µs at ≈343 m/s is 14.5 cm, printed DB = 14 (cm).
    r = parse_line(MANUAL_V3)
    assert abs(r.tof_us * 1e-6 * speed_of_sound(20.0) * 100 - r.db) < 1.0


def test_cf_report_lines():
    assert parse_line(b"Cricket configuration:") is None
    c = parse_line(b"Local temperature value (Celsius): 22.5 // Temperature from the onboard sensor")
    assert c == ConfigLine("Local temperature value (Celsius)", "22.5")
    state = ListenerState({c.name: c.value})
    assert state.temperature_C == 22.5
    assert ListenerState({"Local temperature value (Celsius)": "disabled"}).temperature_C is None
    assert parse_line(b"G CF") is None  # command echo


@pytest.mark.parametrize("bad", [
    b"VR=2.0,ID=1:5e:3c,SP=MIT-0,DB=14,DR=423",          # short id
    b"VR=2.0,ID=1:5e:3c:3c:a:0:0:ba,SP=MIT-0,DB=14,DR=x",  # non-integer DR
    b"VR=2.0,ID=1:5e:3c:3c:a:0:0:ba,SP=MIT-0,DB=14",       # no DR
    b"VR=2.0,ID=1:5e:3c:3c:a:0:0:ba,DR=0",                 # zero time of flight
    b"VR=2.0,ID=1:5e:3c:3c:a:0:0:ba,DR=423VR=2.0,ID=1:5e:3c:3c:a:0:0:ba,DR=5",  # merged lines
    b"VR=2.0,ID=1:5e:3c:3c:a:0:0:ba,SP=\xff,DR=423",       # non-ASCII
])
def test_malformed_lines_raise_parse_error(bad):
    with pytest.raises(CricketParseError):
        parse_line(bad)


def test_speed_of_sound_formula():
    assert speed_of_sound(0.0) == pytest.approx(331.3)
    assert speed_of_sound(20.0) == pytest.approx(343.2, abs=0.05)
    assert speed_of_sound(21.0) - speed_of_sound(20.0) == pytest.approx(0.6, abs=0.02)  # ≈0.17 %/°C


def test_framer_split_and_merged_chunks():
    f = LineFramer()
    data = MANUAL_V3 + b"\r\n" + MANUAL_V1 + b"\r\n"
    out = []
    for i in range(0, len(data), 7):
        out += f.feed(data[i:i + 7])
    assert out == [MANUAL_V3, MANUAL_V1]
    assert f.feed(MANUAL_V3 + b"\n" + MANUAL_V2 + b"\n") == [MANUAL_V3, MANUAL_V2]


def test_framer_resynchronises_after_overlong_garbage():
    f = LineFramer()
    assert f.feed(b"\x00" * 1000) == []
    assert f.buffered <= f.max_line
    assert f.feed(b"more garbage\n" + MANUAL_V3 + b"\n") == [MANUAL_V3]
    assert f.overlong == 1


SITE = {
    "site": {"name": "t", "epoch_window_s": 0.4},
    "sensor": [{"id": "us-1", "kind": "distance", "position": [0.0, 0.0, 3.0], "sigma": {"d": 0.003},
                "ultrasound": {"beacon_id": "1:5e:3c:3c:a:0:0:ba", "T_C": 21.0, "offset_us": 10.0}}],
    "device": [{"id": "lst-A", "driver": "cricket", "transport": "loop://", "target": "A"}],
}


def _driver(link):
    site = parse_site(SITE)
    return CricketDriver(site.devices["lst-A"], site, link)


def test_converter_distance_from_tof_and_temperature(link):
    drv = _driver(link)
    drv.handle_bytes(MANUAL_V3 + b"\r\n", LineFramer(), 123)
    (obs,) = link.obs
    assert obs.kind == "distance" and obs.sensor == "us-1" and obs.target == "A"
    assert obs.values["d"] == pytest.approx(speed_of_sound(21.0) * (423 - 10) * 1e-6)
    assert obs.cov[0, 0] == pytest.approx(0.003**2)
    assert obs.raw["tof_us"] == 423 and obs.raw["T_C"] == 21.0 and obs.t_device == 207040
    # A temperature reported by the unit (G CF) takes precedence over the site's fixed value.
    drv.handle_bytes(b"Local temperature value (Celsius): 25.0\r\n" + MANUAL_V3 + b"\r\n", LineFramer(), 124)
    assert link.obs[-1].raw["T_C"] == 25.0
    assert link.obs[-1].seq == obs.seq == UNSTAMPED  # numbered by the publishing link (SeqStamper), not the driver


def test_unknown_beacon_is_reported_not_dropped(link):
    drv = _driver(link)
    drv.handle_bytes(b"VR=2.0,ID=1:1:1:1:a:0:0:1,SP=X,DB=1,DR=423,TM=1,TS=2\n", LineFramer(), 1)
    assert link.obs == []
    assert link.counters["unknown_beacon"] == 1
    assert link.diags[0][0] == "unknown_sensor"


good_lines = st.sampled_from([MANUAL_V3, MANUAL_V1, MANUAL_V2, b"Mode: Listener", b"G CF"])


@settings(max_examples=400, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=300), good_lines.map(lambda l: l + b"\r\n")), max_size=30),
       st.lists(st.integers(1, 64), min_size=1, max_size=10))
def test_fuzz_driver_never_raises_and_resynchronises(chunks, cuts):
    """Random bytes, truncations and merges never raise out of the driver; a good line after a
    newline is always recovered, and the buffer stays bounded."""
    from tests.support.links import RecordingLink
    link = RecordingLink()
    drv = _driver(link)
    framer = LineFramer()
    stream = b"".join(chunks)
    pos = 0
    i = 0
    while pos < len(stream):
        n = cuts[i % len(cuts)]
        drv.handle_bytes(stream[pos:pos + n], framer, 1)
        assert framer.buffered <= framer.max_line
        pos += n
        i += 1
    before = len(link.obs)
    drv.handle_bytes(b"\n" + MANUAL_V3 + b"\r\n", framer, 2)
    assert len(link.obs) == before + 1
    assert math.isfinite(link.obs[-1].values["d"])
    assert np.all(np.isfinite(link.obs[-1].cov))
