"""Issue 31: a Watchman radio's packets (drivers/lighthouse_watchman.py) from documented bytes:
libsurvive's own worked example of Lighthouse 1 light data (src/driver_vive.c, the comment above
`read_light_data`), the mode-switch command a capture carries, and packets built field by field
from the layouts in the module docstring."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.lighthouse_config import DeviceConfig
from drivers.lighthouse_receiver import Imu, Receiver, Sync
from drivers.lighthouse_reports import Gen2Hit, Gen2Sync, LightPulse, ReportError, lightcap_usb_v1
from drivers.lighthouse_watchman import (
    IGNORED_AFTER_MODE_SWITCH,
    Mode,
    Watchman,
    light_raw0,
    mode_switch,
    rf_packets,
)

# libsurvive's example: sensors 5 (3 edges), 10 (1), 9 (2), 5 (0), 12 (0); nine time deltas; the
# last edge at 0x5bb4f6 = 6010102 ticks
EXAMPLE = bytes.fromhex("2b514a2860" "c72ee666841ffb310bd901dacadb02e402" "f6b45b")
#: its table: (photodiode, start, end) by start time
EXAMPLE_PULSES = [(12, 5799310, 5805269), (5, 5818427, 5822399), (9, 6009018, 6009399),
                  (5, 6009235, 6010102), (10, 6009325, 6009746)]  # fmt: skip
SET_REPORT_RF = bytes.fromhex("2109ff0300000900")  # the setup of the captures' mode switches


def test_libsurvives_worked_example_of_lighthouse_1_light():
    pulses = light_raw0(0x0000, EXAMPLE, reference=6_000_000)
    assert [(p.sensor, p.timecode, p.timecode + p.length) for p in pulses] == EXAMPLE_PULSES


def test_light_times_take_the_packet_times_top_byte_nearest_the_last_imu_sample():
    top = 0x37
    pulses = light_raw0(top << 8, EXAMPLE, reference=(top << 24) + 6_000_000)
    assert pulses[0].timecode == (top << 24) + 5799310
    # the packet's top byte one too high (it ticked over before the light's three bytes did)
    late = light_raw0((top + 1) << 8, EXAMPLE, reference=(top << 24) + 6_000_000)
    assert late == pulses


def test_light_data_that_does_not_decode_is_an_error_not_pulses():
    # photodiode 1 straddling one edge and photodiode 2 none: both pulses would start on one edge
    with pytest.raises(ReportError, match="share a start edge"):
        light_raw0(0, bytes([1 << 3 | 1, 2 << 3, 0x81, 0x81, 0x81, 0x10, 0, 0]), 0x10)
    assert light_raw0(0, bytes(3), 0) == []  # three bytes or fewer: no light


def test_radio_reports_carry_one_or_two_packets():
    p1 = bytes([0x12, 4, 0x34, 0xE2, 0xAA, 0xBB]) + bytes(23)
    p2 = bytes([0x56, 2, 0x78, 0x01]) + bytes(25)
    assert rf_packets(b"\x23" + p1) == [(0x1234, bytes([0xE2, 0xAA, 0xBB]))]
    assert rf_packets(b"\x24" + p1 + p2) == [(0x1234, bytes([0xE2, 0xAA, 0xBB])), (0x5678, b"\x01")]
    with pytest.raises(ReportError, match="announces 40"):
        rf_packets(b"\x23" + bytes([0, 40, 0]) + bytes(26))
    with pytest.raises(ReportError, match="not a radio report"):
        rf_packets(b"\x25" + p1)


def test_mode_switch_commands_as_the_captures_carry_them():
    assert mode_switch(SET_REPORT_RF, bytes.fromhex("ff8706010100020000")) == Mode.RAW1
    assert mode_switch(SET_REPORT_RF, bytes.fromhex("ff8706010000020000")) == Mode.RAW0
    assert mode_switch(SET_REPORT_RF, bytes.fromhex("ff8706010100020100")) == Mode.RAW2
    assert mode_switch(SET_REPORT_RF, bytes.fromhex("ff8703000100")) is None  # another command
    assert mode_switch(bytes.fromhex("a1011103000040"), bytes(8)) is None  # a GET_REPORT


def _imu_bytes(lsb: int, accel=(10, -20, 4096), gyro=(1, 2, 3)) -> bytes:
    return bytes([lsb]) + struct.pack("<6h", *accel, *gyro)


def test_v1_packet_status_event_with_imu_then_light():
    w = Watchman()
    payload = bytes([0xE8]) + _imu_bytes(0x9A) + EXAMPLE
    items = w.packet(0x0000, payload, reference=6_000_000, v1=True, lh2=False)
    assert items.problem is None
    assert [(s.accel, s.gyro, s.timecode) for s in items.imu] == [((10, -20, 4096), (1, 2, 3), 0x9A00)]
    assert [(p.sensor, p.timecode) for p in items.pulses] == [(s, t) for s, t, _ in EXAMPLE_PULSES]


def test_v1_battery_then_input_then_heartbeat():
    w = Watchman()
    # battery byte, then an input event (button + trigger + touchpad), then light
    payload = bytes([0xE1, 0x64, 0xF7, 0x01, 0x80]) + struct.pack("<hh", 100, -100) + EXAMPLE
    items = w.packet(0, payload, 6_000_000, v1=True, lh2=False)
    assert items.problem is None and not items.imu and len(items.pulses) == 5
    assert w.packet(0, bytes([0xE2]) + EXAMPLE, 0, v1=True, lh2=False).pulses == []  # heartbeat: nothing
    bad = w.packet(0, bytes([0xE6]) + EXAMPLE, 0, v1=True, lh2=False)
    assert bad.problem and not bad.pulses  # a status event of an unknown kind: the packet is dropped


def _raw1_items(channel: int, sync24: int, sensor: int, hit24: int) -> bytes:
    sync = (sync24 << 2) | (1 << 26)  # bit 1 clear: a sync, its OOTX bit set
    hit = (sensor << 27) | (hit24 << 3) | 2
    return bytes([channel << 4 | 1]) + struct.pack("<II", sync, hit)


def test_v2_packet_on_lighthouse_2_after_the_switch_to_raw_mode_1():
    w = Watchman()
    w.control_request(SET_REPORT_RF, bytes.fromhex("ff8706010100020000"))
    packet = bytes([0x90]) + _imu_bytes(0x11) + _raw1_items(7, 0x123456, 9, 0x123999)
    for _ in range(IGNORED_AFTER_MODE_SWITCH):  # the old mode's packets
        assert w.packet(0x0102, packet, 0, v1=False, lh2=True).imu == []
    for _ in range(19):  # after a request, light waits for 19 packets without it
        assert w.packet(0x0102, bytes([0x80]) + _imu_bytes(0x11), 0, v1=False, lh2=True).raw == []
    items = w.packet(0x0102, packet, 0, v1=False, lh2=True)
    assert items.problem is None and items.imu[0].timecode == 0x01021100
    assert items.raw == [Gen2Sync(7, 0x123456, 1, 0), Gen2Hit(7, 9, 0x123999, False)]


def test_v2_metadata_and_input_are_skipped_by_their_lengths():
    w = Watchman(mode=Mode.RAW1)
    # IMU, metadata (battery), input (knuckles: A1 and 7 bytes), light
    payload = bytes([0xF0]) + _imu_bytes(1) + bytes([0x80, 0x55]) + bytes([0x00, 0xA1]) + bytes(7)
    items = w.packet(0, payload + _raw1_items(3, 1, 2, 3), 0, v1=False, lh2=True)
    assert items.problem is None and len(items.imu) == 1 and len(items.raw) == 2
    unknown = w.packet(0, bytes([0xC0]) + _imu_bytes(1) + bytes([0x77]), 0, v1=False, lh2=True)
    assert unknown.problem and len(unknown.imu) == 1  # what came before an unknown marker is kept


def test_lighthouse_2_before_raw_mode_1_gives_no_light():
    w = Watchman()
    items = w.packet(0, bytes([0x90]) + _imu_bytes(1) + _raw1_items(3, 1, 2, 3), 0, v1=False, lh2=True)
    assert items.imu == [] and items.raw == []  # libsurvive asks for raw mode 1 and drops it


def test_first_generation_tracker_light_report():
    entries = struct.pack("<HHI", 3, 250, 123456) + struct.pack("<HHI", 0xFF, 0, 0) + bytes(8 * 5)
    assert lightcap_usb_v1(b"\x21" + entries)[:1] == [LightPulse(3, 123456, 250)]
    assert len(lightcap_usb_v1(b"\x21" + entries)) == 6  # the zero entries are photodiode 0


def _radio_receiver(model: str) -> Receiver:
    pts = np.zeros((24, 3))
    doc = {"device_serial_number": "LHR-TEST", "model_number": model,
           "lighthouse_config": {"modelPoints": pts.tolist(), "modelNormals": pts.tolist()}}  # fmt: skip
    return Receiver(config=DeviceConfig.from_json(doc))


def test_receiver_turns_a_wands_packets_into_imu_samples_and_lighthouse_1_pulses():
    rx = _radio_receiver("Vive Controller MV")
    assert rx.config is not None and rx.config.radio_v1
    light = bytes([3 << 3, 0xC8, 0x01, 0x00, 0x10, 0x00])  # photodiode 3, 200 ticks, ending at 0x1000
    payload = bytes([0xE8]) + _imu_bytes(0x10) + light
    packet = bytes([0x00, len(payload) + 1, 0x00]) + payload
    events = rx.report(b"\x23" + packet + bytes(29 - len(packet)))
    assert [e.sample.timecode for e in events if isinstance(e, Imu)] == [0x1000]
    assert rx.gen1.counters["pulses"] == 1 and rx.counters["radio_problems"] == 0
    assert not _radio_receiver("Knuckles Right").config.radio_v1  # type: ignore[union-attr]


def test_receiver_on_lighthouse_2_radio_gives_syncs():
    rx = _radio_receiver("VIVE Tracker Pro MV")
    rx.control_request(SET_REPORT_RF, bytes.fromhex("ff8706010100020000"))
    rx.watchman.ignore = rx.watchman.without_light = 0
    body = bytes([0x90]) + _imu_bytes(0x11) + _raw1_items(7, 0x345678, 9, 0x345999)
    packet = bytes([0x01, len(body) + 1, 0x02]) + body
    events = rx.report(b"\x23" + packet + bytes(29 - len(packet)))
    assert rx.gen == 2 and any(isinstance(e, Sync) and e.channel == 7 for e in events)


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=60), st.sampled_from([0x23, 0x24]), st.booleans())
def test_fuzzed_radio_reports_never_raise(data, rid, lh2):
    rx = _radio_receiver("Vive Controller MV" if lh2 else "Knuckles Right")
    if lh2:
        rx.control_request(SET_REPORT_RF, bytes.fromhex("ff8706010100020000"))
    before = rx.counters["malformed"] + rx.counters["radio_problems"] + rx.counters["radio_packets"]
    rx.report(bytes([rid]) + data)
    assert rx.counters["malformed"] + rx.counters["radio_problems"] + rx.counters["radio_packets"] > before
