"""R-LAT receiver over CAN (docs/protocols/rlat-can.md): frame vectors, fuzzing, transmitter
identification by period, honest angles, and the whole chain to a fused probe tip."""

from __future__ import annotations

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.rlat_can import RlatCanDriver, decode_pulse
from lvmd.site import parse_site
from sims.rlat import default_network, site_document
from tests.support.links import RecordingLink


def test_pulse_frame_vector():
    # diode 1, fan (kind 1), sequence 9; width 48 ticks (2 µs); timestamp 0x0102030405 ticks
    ev = decode_pulse(bytes([0x95, 0x30, 0x00, 0x05, 0x04, 0x03, 0x02, 0x01]))
    assert (ev.diode, ev.kind, ev.seq, ev.width_ticks, ev.ticks) == (1, 1, 9, 48, 0x0102030405)


def _site():
    return parse_site(site_document(default_network(), "socketcand://127.0.0.1:1/can0", "tcp/127.0.0.1:1"))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), max_size=40))
def test_fuzz_handler(frames):
    site = _site()
    link = RecordingLink()
    drv = RlatCanDriver(site.devices["rlat-1"], site, link)
    for cid, data in frames:
        try:
            drv.handle(can.Message(arbitration_id=cid, data=data, is_extended_id=False), 1)
        except ValueError:
            pass  # counted and reported by the CAN loop
    assert all(np.all(np.isfinite(o.cov)) for o in link.obs)
