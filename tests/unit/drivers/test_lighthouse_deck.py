"""drivers/lighthouse_deck*.py (issue 31 item 5): the Bitcraze deck's frames from documented bytes
(bitcraze/lighthouse-fpga's readme: the frame layout; its print_frame.py's example log: two sweeps
of channel 1 giving azimuth −30.285°, elevation 4.576°), resynchronisation on bad padding, both
bitstream versions, the OOTX bits, and fuzzing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.lighthouse_deck import DeckDecoder, period_ticks
from drivers.lighthouse_deck_frames import DeckFramer, DeckPulse, parse_frame
from lvmd.sensors.rlat import lighthouse_angles


def _v2(sensor, npoly, width, offset, beam, ts) -> bytes:
    w0 = sensor | npoly << 2 | width << 8
    return b"".join(w.to_bytes(3, "little") for w in (w0, offset, beam, ts))


SYNC = b"\xff" * 12
#: print_frame.py's log: "Sensor: 0 TS:543291 Width: 141 Mode: 1(0) SyncTime: 28992 BeamWord:1a639" and
#: "Sensor: 1 TS:56be78 Width: 110 Mode: 1(0) SyncTime: 70714 BeamWord:175a5 Azimuth: -30.285°, Elevation: 4.576°"
LOG = [_v2(1, 0, 0x141, 28992, 0x1A639, 0x543291), _v2(1, 0, 0x110, 70714, 0x175A5, 0x56BE78)]


def test_the_documented_example_gives_bitcrazes_angles():
    framer, dec = DeckFramer(2), DeckDecoder(2)
    pulses = framer.feed(b"\x12\x34" + SYNC + b"".join(LOG))
    assert pulses[0] == DeckPulse(1, 0x543291, 0x141, 0, 0, 28992, 0x1A639)
    pairs = [pr for p in pulses for pr in dec.pulse(p)]
    assert len(pairs) == 1
    h0, h1 = pairs[0]
    assert (h0.plane, h1.plane) == (0, 1) and period_ticks(0) == 959_000
    tp, cov, _ = lighthouse_angles(2, np.array([h0.angle, h1.angle]), 2e-5, None, 50.0521)
    assert math.degrees(tp[0]) == pytest.approx(-30.285, abs=5e-4)
    assert math.degrees(tp[1]) == pytest.approx(4.576, abs=5e-4)


def test_bad_padding_waits_for_the_next_sync_frame():
    framer = DeckFramer(2)
    bad = bytearray(LOG[0])
    bad[5] |= 0x02  # a padding bit of the sync-offset word
    stream = SYNC + LOG[0] + bytes(bad) + LOG[1] + LOG[0] + SYNC + LOG[1]
    got = []
    for k in range(0, len(stream), 5):  # any chunking
        got += framer.feed(stream[k : k + 5])
    assert [p.timestamp for p in got] == [0x543291, 0x56BE78]  # the frames between are not guessed
    assert framer.counters["bad_padding"] == 1 and framer.counters["sync_frames"] == 2


def test_bitstream_1_frames():
    ts = 0x1234567
    frame = ((5 << 29) | ts).to_bytes(4, "little") + (0x0602).to_bytes(2, "little") + b"\x00"
    assert parse_frame(frame, 1) == DeckPulse(5, ts, 0x0602)
    assert parse_frame(frame[:6] + b"\x01", 1) is None
    framer = DeckFramer(1)
    assert framer.feed(b"\xff" * 7 + frame + frame) == [DeckPulse(5, ts, 0x0602)] * 2


def test_a_frame_without_channel_or_offset_is_counted():
    dec = DeckDecoder(2)
    assert dec.pulse(parse_frame(_v2(0, 0x20, 1, 5, 0, 9))) == []  # nPoly bit 5: no polynomial found
    assert dec.pulse(parse_frame(_v2(0, 2, 1, 0, 0, 9))) == []  # offset 0: none found
    assert dec.counters["no_channel"] == 1 and dec.counters["no_offset"] == 1


def test_the_slow_bits_are_decoded_into_the_factory_calibration():
    from sims.lighthouse_deck import CALS, lh2_payload, ootx_bits

    channel, period = 4, period_ticks(4)
    bits = ootx_bits(lh2_payload(0xDADD6923, channel, CALS[0]))
    dec = DeckDecoder(2)
    for k, bit in enumerate([1, 0, 1] + bits):
        t_sync48 = 1_000_000 + k * period
        for sensor in range(4):  # every photodiode sees each revolution: one bit per revolution
            off = 200_000 + 1000 * sensor
            ts = (t_sync48 + 8 * off) // 2 % (1 << 24)
            dec.pulse(DeckPulse(sensor, ts, 300, channel, bit, off, 0))
    ch = dec.channels[channel]
    assert ch.ootx_id == 0xDADD6923 and ch.ootx.stats["packets"] == 1
    for plane in (0, 1):
        for key, value in CALS[0][plane].items():
            assert ch.cal[plane][key] == pytest.approx(value, abs=2e-3 * max(1, abs(value)))  # half floats


@given(st.binary(max_size=200), st.sampled_from([1, 2]))
def test_any_bytes_give_pulses_or_nothing(data, version):
    framer, dec = DeckFramer(version), DeckDecoder(version)
    for p in framer.feed(b"\xff" * (12 if version == 2 else 7) + data):
        assert 0 <= p.sensor < (4 if version == 2 else 8)
        dec.pulse(p)
