"""drivers/lighthouse_reports.py (issue 31 item 2): the Lighthouse 1 capture's light reports give
libsurvive's pulses (its `C` lines) exactly: every one of them, and nothing else once the tracker's
configuration has been read and libsurvive starts (0.94 s in; before, the capture holds 3,614
pulses it never printed). Documented bytes, and malformed reports refused."""

from __future__ import annotations

import gzip
import struct
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.lighthouse_config import REPORT_CONFIG_READ
from drivers.lighthouse_reports import (
    Gen2Hit,
    Gen2Sync,
    ImuSample,
    LightPulse,
    ReportError,
    imu_samples,
    lightcap_lh1,
    lightcap_raw1,
)
from drivers.usbmon import read_usbmon

DATA = Path(__file__).resolve().parents[2] / "data" / "lighthouse"
TRACKER = 121  # the Vive Tracker of index-lhv1 (its .usbdevs: T2, libsurvive's T20)


def test_the_lh1_capture_gives_libsurvives_pulses_exactly():
    recs = list(read_usbmon(DATA / "index-lhv1.pcap.gz"))
    ref = Counter()
    with gzip.open(DATA / "index-lhv1.ref.rec.gz", "rt") as f:
        for line in f:
            p = line.split()
            if len(p) == 6 and p[1] == "T20" and p[2] == "C":
                ref[LightPulse(int(p[3]), int(p[4]), int(p[5]))] += 1
    assert sum(ref.values()) == 65_565
    reports = [r for r in recs if r.device == TRACKER and r.transfer == "interrupt" and r.event == "C"
               and r.data[:1] == b"\x25"]
    flat = [(r.index, p) for r in reports for p in lightcap_lh1(r.data)]
    # libsurvive begins at its first pulse, after the tracker's configuration and mode reports
    # (0.94 s into the capture, two entries into a report); from there on the two are the same pulses
    first = next(k for k, (_, p) in enumerate(flat) if p in ref)
    config_done = max(r.index for r in recs if r.device == TRACKER and r.transfer == "control" and r.event == "C"
                      and r.data[:2] == bytes([REPORT_CONFIG_READ, 0]))
    assert flat[first][0] > config_done
    after = Counter(p for _, p in flat[first:])
    before = Counter(p for _, p in flat[:first])
    assert after == ref  # every pulse, each as often, nothing more
    assert sum(before.values()) == 3_614 and not (set(before) & set(ref))


def test_documented_bytes():
    entries = [(3, 299, 858_565_494), (0xFF, 0xFFFF, 0xFFFFFFFF), (31, 7, 1)] + [(0xFE, 0, 0)] * 6
    report = bytes([0x25]) + b"".join(struct.pack("<BHI", *e) for e in entries)
    assert len(report) == 64
    assert lightcap_lh1(report) == [LightPulse(3, 858_565_494, 299), LightPulse(31, 1, 7)]


@pytest.mark.parametrize("report", [b"", b"\x24" + bytes(63), b"\x25\x01\x02"])
def test_malformed_reports_are_refused(report):
    with pytest.raises(ReportError):
        lightcap_lh1(report)


@given(st.binary(max_size=80))
def test_any_bytes_give_pulses_or_a_report_error(data):
    try:
        pulses = lightcap_lh1(b"\x25" + data)
    except ReportError:
        return
    assert len(pulses) <= 9 and all(0 <= p.sensor <= 0xFD for p in pulses)


# --- Lighthouse 2 raw mode 1 (0x28) and the IMU report (0x20) -----------------------------------
def _raw1(*items: bytes) -> bytes:
    body = b"".join(items)
    return bytes([0x28, len(body)]) + body + bytes(62 - len(body))


def test_raw1_documented_bytes():
    channel = bytes([(10 << 4) | 1])  # cccc ?F?C: channel 10
    sync = struct.pack("<I", (0x123456 << 2) | (1 << 26))  # bit 1 clear: a sync, OOTX bit 1
    hit = struct.pack("<I", (17 << 27) | (0xABCDEF << 3) | 4 | 2)  # sensor 17, half tick
    raw = lightcap_raw1(_raw1(channel, sync, hit))
    assert raw.problem is None
    assert raw.items == [Gen2Sync(10, 0x123456, 1, 0), Gen2Hit(10, 17, 0xABCDEF, True)]


@pytest.mark.parametrize(("body", "why"), [
    (struct.pack("<I", 2), "before any channel"),
    (bytes([0x0B]), "undocumented"),
    (bytes([0x61, 0x00, 0x01]), "left"),
])
def test_raw1_malformed_items_stop_the_report_with_a_reason(body, why):
    raw = lightcap_raw1(_raw1(body))
    assert raw.items == [] and why in raw.problem


@given(st.binary(max_size=70))
def test_any_bytes_give_items_or_a_report_error(data):
    try:
        raw = lightcap_raw1(b"\x28" + data)
    except ReportError:
        return
    assert all(0 <= i.channel < 16 and 0 <= i.time24 < 1 << 24 for i in raw.items)


def test_imu_documented_bytes():
    samples = [(-1416, -3901, -475, 10, -4, 15, 1_697_804_796, 1), (1, 2, 3, 4, 5, 6, 7, 2), (0,) * 8]
    report = bytes([0x20]) + b"".join(struct.pack("<6hIB", *s) for s in samples)
    assert len(report) == 52
    got = imu_samples(report)
    assert got[0] == ImuSample((-1416, -3901, -475), (10, -4, 15), 1_697_804_796, 1) and len(got) == 3
    with pytest.raises(ReportError):
        imu_samples(b"\x21" + report[1:])
