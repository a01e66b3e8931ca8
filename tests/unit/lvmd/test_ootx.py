"""lvmd/sensors/ootx.py: OOTX frames built bit by bit as the module's docstring frames them (the
captures' own frames are tested in tests/unit/drivers/test_lighthouse_decode.py)."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from lvmd.sensors.ootx import MAX_ERASURES, OotxDecoder, parse_payload


def _bits(payload: bytes) -> list[int]:
    """Preamble (17 zeros, a one), then 16-bit words each followed by a sync bit of 1."""
    padded = payload + bytes(len(payload) & 1)
    frame = struct.pack("<H", len(payload)) + padded + struct.pack("<I", zlib.crc32(payload))
    out = [0] * 17 + [1]
    for k in range(0, len(frame), 2):
        word = frame[k : k + 2]
        out += [int(b) for byte in word for b in f"{byte:08b}"] + [1]
    return out


def _lh2_payload(bsid: int = 0xDADD6923, channel: int = 10) -> bytes:
    halves = np.array([0.0, -0.0074, -0.047, 0.046], "<f2").tobytes()  # phase[2], tilt[2]
    rest = np.array([0.155, 0.326], "<f2").tobytes()  # curve[2]
    gib = np.array([2.37, 2.71, -0.0044, -0.0036], "<f2").tobytes()
    ogee = np.array([0.48, 0.97, -0.177, -0.219], "<f2").tobytes()
    return (struct.pack("<HI", (34 << 6) | 8, bsid) + halves + bytes([1, 0]) + rest + struct.pack("<3b", -8, 127, 0)
            + gib + bytes([0x80 | channel, 0]) + ogee + struct.pack("<H", 0x1234))  # fmt: skip


def test_a_frame_decodes_to_its_payload_and_calibration():
    payload = _lh2_payload()
    d = OotxDecoder()
    got = [p for p in (d.push(b) for b in [1, 0, 1] + _bits(payload)) if p is not None]
    assert got == [payload] and d.stats["packets"] == 1
    info = parse_payload(payload)
    assert info.gen == 2 and info.id == 0xDADD6923 and info.channel == 10 and info.accel == (-8, 127, 0)
    assert info.axes[1].tilt == pytest.approx(0.046, abs=1e-4) and info.axes[0].ogeemag == pytest.approx(-0.177, abs=1e-3)


def test_a_flipped_bit_is_a_bad_crc_and_a_zero_sync_bit_abandons_the_frame():
    bits = _bits(_lh2_payload())
    flipped = list(bits)
    flipped[40] ^= 1
    d = OotxDecoder()
    assert all(d.push(b) is None for b in flipped) and d.stats["bad_crcs"] == 1
    bad_sync = list(bits)
    bad_sync[18 + 16] = 0  # the sync bit after the length word
    d = OotxDecoder()
    assert all(d.push(b) is None for b in bad_sync) and d.stats["bad_sync_bits"] == 1


def _data_bits(bits: list[int]) -> list[int]:
    """Indices of the frame's data bits (not the preamble, not a sync bit)."""
    return [i for i in range(18, len(bits)) if (i - 17) % 17]


def test_missed_bits_are_resolved_by_the_crc_up_to_the_limit():
    payload = _lh2_payload()
    bits = _bits(payload)
    data = _data_bits(bits)
    for n in (1, MAX_ERASURES):
        missed = list(bits)
        for i in data[5 :: len(data) // n][:n]:  # spread over the frame, the length word included
            missed[i] = -1
        d = OotxDecoder()
        assert [p for p in (d.push(b) for b in missed) if p] == [payload]
        assert d.stats["erasures_resolved"] == 1 and d.stats["bad_crcs"] == 0


def test_too_many_missed_bits_or_a_wrong_one_spoil_only_their_frame():
    payload = _lh2_payload()
    bits = _bits(payload)
    data = _data_bits(bits)
    too_many = list(bits)
    for i in data[40 : 40 + MAX_ERASURES + 1]:
        too_many[i] = -1
    wrong = list(bits)
    wrong[data[30]] = -1
    wrong[data[60]] ^= 1  # a bit received wrong: no setting of the unknown one passes the CRC
    for spoiled in (too_many, wrong):
        d = OotxDecoder()
        assert all(d.push(b) is None for b in spoiled) and d.stats["bad_crcs"] == 1
        assert [p for p in (d.push(b) for b in bits) if p] == [payload]


def test_short_or_unknown_payloads_are_refused():
    with pytest.raises(ValueError, match="protocol"):
        parse_payload(struct.pack("<H", 3) + bytes(40))
    with pytest.raises(ValueError):
        parse_payload(b"\x01")
