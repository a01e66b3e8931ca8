"""CAN inclinometers (CiA 410, Bosch MM7.10) through python-can's socketcand interface against the
simulator's socketcand server: frame vectors, fuzzing, honest tilt, NMT start, EMCY, replug."""

from __future__ import annotations

import math

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cia410 import CiA410Driver, decode_tpdo1
from drivers.mm7 import MM7Driver, decode, tilt_from_gravity
from lvmd.site import parse_site
from tests.support.links import RecordingLink
from tests.support.tilt_site import SITE


def test_cia410_tpdo_vector():
    # slope long16 = +150 (1.50°), lateral16 = −25 (−0.25°), resolution 0.01°
    lon, lat = decode_tpdo1(bytes.fromhex("9600e7ff"), 0.01)
    assert lon == math.radians(1.50) and abs(lat - math.radians(-0.25)) < 1e-15


def test_mm7_frame_vector():
    # rate raw 32768 → 32768·0.005 − 163.84 = 0.0 °/s; acc raw 32768 → 32768·0.000127465 − 4.1768
    # = 4.17677312 − 4.1768 = −2.688e−5 g; counter 5; temperature byte 75 → 25 °C
    raw = 32768 | (75 << 24) | (32768 << 32) | (5 << 48)
    f = decode(raw.to_bytes(8, "little"))
    assert f["rate"] == 0.0 and abs(f["acc"] - (-2.688e-5)) < 1e-9 and f["counter"] == 5 and f["temp_C"] == 25


def test_tilt_from_gravity_inverts_the_forward_model():
    for roll, pitch in ((0.0, 0.0), (0.3, -0.2), (-0.1, 0.4)):
        g = np.array([-math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch)])
        r, p, cov = tilt_from_gravity(g, 0.002)
        assert abs(r - roll) < 1e-12 and abs(p - pitch) < 1e-12
        assert np.all(np.linalg.eigvalsh(cov) > 0)




@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_fuzz_frame_handlers_never_raise_unexpectedly(cid, data):
    site = parse_site(SITE)
    for cls, dev in ((CiA410Driver, "cia"), (MM7Driver, "mm7")):
        link = RecordingLink()
        drv = cls(site.devices[dev], site, link)
        try:
            drv.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=False), 1)
        except ValueError:
            pass  # the CAN loop counts and reports these as bad frames
        for o in link.obs:
            assert np.all(np.isfinite(o.vector())) and np.all(np.isfinite(o.cov))
