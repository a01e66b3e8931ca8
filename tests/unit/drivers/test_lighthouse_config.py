"""drivers/lighthouse_config.py (issue 31 item 2): each real capture's configuration reads, from its
captured feature reports, to exactly the JSON libsurvive printed for the same device (its CONFIG
line), for the same devices; the reader's stream from documented bytes; bad streams refused."""

from __future__ import annotations

import gzip
import json
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.lighthouse_config import ConfigError, ConfigReader, config_from_capture
from drivers.usbmon import read_usbdevs, read_usbmon

DATA = Path(__file__).resolve().parents[2] / "data" / "lighthouse"


def _reference_configs(name: str) -> dict[str, dict]:
    out = {}
    with gzip.open(DATA / f"{name}.ref.rec.gz", "rt") as f:
        for line in f:
            parts = line.split(" ", 3)
            if len(parts) == 4 and parts[2] == "CONFIG":
                doc = json.loads(parts[3])
                out[doc["device_serial_number"]] = doc
    return out


@pytest.mark.parametrize(("name", "serials"), [
    ("lh2_test_cal", {"LHR-EA80BDA9"}),
    ("index-lhv1", {"LHR-48A54FB6", "LHR-A824C054"}),  # the third device's was not captured
])
def test_each_capture_gives_libsurvives_configuration_of_each_device(name, serials):
    recs = list(read_usbmon(DATA / f"{name}.pcap.gz"))
    ref = _reference_configs(name)
    got = {}
    for dev in read_usbdevs(DATA / f"{name}.pcap.gz.usbdevs"):
        c = config_from_capture(recs, dev.bus, dev.address)
        if c is not None:
            got[c.serial] = c
    assert set(got) == set(ref) == serials
    for serial, c in got.items():
        assert c.raw == ref[serial]  # the same JSON, to the last digit
        lc = ref[serial]["lighthouse_config"]
        np.testing.assert_array_equal(c.points, np.array(lc["modelPoints"]))
        np.testing.assert_allclose(np.linalg.norm(c.normals, axis=1), 1.0, atol=1e-3)
        assert len(c.points) >= 20 and {"acc_bias", "acc_scale", "gyro_bias"} <= set(c.imu)


def _reports(doc: dict, extra: bytes = b"", chunk: int = 62) -> list[bytes]:
    z = zlib.compress(json.dumps(doc).encode()) + extra
    out = [bytes([0x10, len(z) >> 8, len(z) & 0xFF]) + b"\0" * 61]
    for i in range(0, len(z), chunk):
        part = z[i : i + chunk]
        out.append(bytes([0x11, len(part)]) + part + b"\0" * (62 - len(part)))
    return [*out, bytes([0x11, 0]) + b"\0" * 62]


DOC = {"device_serial_number": "LHR-TEST", "lighthouse_config": {"modelPoints": [[0, 0, 0.01], [0.02, 0, 0]],
       "modelNormals": [[0, 0, 1], [1, 0, 0]]}, "imu": {"acc_bias": [0, 0, 0], "acc_scale": [1, 1, 1]}}


def test_the_stream_from_documented_bytes():
    r = ConfigReader()
    reports = _reports(DOC)
    assert not any(r.feed(x) for x in reports[:-1]) and r.feed(reports[-1])
    assert r.config == DOC and r.device.serial == "LHR-TEST" and r.device.points.shape == (2, 3)
    r2 = ConfigReader()  # a read that starts again (a 0x10 report) forgets what came before
    for x in [*_reports({"x": 1})[:2], *_reports(DOC)]:  # the first read never ends
        r2.feed(x)
    assert r2.config == DOC


def test_bad_streams_are_refused():
    short = _reports(DOC)
    with pytest.raises(ConfigError, match="announced"):
        reader = ConfigReader()
        for x in [short[0], short[1], short[-1]]:
            reader.feed(x)
    corrupt = _reports(DOC)
    corrupt[1] = corrupt[1][:2] + b"\xff" * 62
    with pytest.raises(ConfigError, match="does not decode"):
        reader = ConfigReader()
        for x in corrupt:
            reader.feed(x)
    reader = ConfigReader()
    for x in _reports({"device_serial_number": "x"}):
        reader.feed(x)
    with pytest.raises(ConfigError, match="not a Lighthouse"):
        _ = reader.device


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=64), max_size=20))
def test_random_reports_raise_only_config_errors(reports):
    reader = ConfigReader()
    try:
        for x in [bytes([0x10, 0, 10]), *reports, bytes([0x11, 0])]:
            reader.feed(x)
        if reader.done:
            _ = reader.device
    except ConfigError:
        pass
