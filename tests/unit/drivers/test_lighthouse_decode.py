"""Issue 31: the shared captures decoded by lvmd against libsurvive's decode of the same bytes
(tests/data/lighthouse, MIT). A hit is matched by (base station, photodiode, timecode, plane);
the goals are the issue's: ≥ 97 % of libsurvive's hits found, ≤ 3 % of lvmd's absent from it
(counted from libsurvive's first hit on: before it libsurvive is still locking on), |Δangle|
median ≤ 20 µrad and 99th percentile ≤ 200 µrad. Beyond the goals, each angle must equal the
reference to the precision libsurvive prints it with (`%e`: 7 digits for B lines; `%f`: 1e-6 rad
for A lines)."""

from __future__ import annotations

import gzip
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from drivers.lighthouse_capture import decode_capture
from drivers.lighthouse_receiver import Hit, Sync
from lvmd.sensors.ootx import OotxDecoder, parse_payload

DATA = Path(__file__).resolve().parents[2] / "data" / "lighthouse"


def _reference(name: str, kind: str) -> dict[tuple[int, int, int, int], float]:
    """libsurvive's hits of the tracker T20: B lines `channel sensor timecode plane angle`,
    A lines `sensor acode timecode length angle lh` (plane = acode bit 0)."""
    out = {}
    with gzip.open(DATA / name, "rt", errors="replace") as f:
        for line in f:
            p = line.split()
            if kind == "B" and len(p) == 8 and p[1:3] == ["T20", "B"]:
                out[(int(p[3]), int(p[4]), int(p[5]), int(p[6]))] = float(p[7])
            elif kind == "A" and len(p) == 9 and p[1:3] == ["T20", "A"]:
                out[(int(p[8]), int(p[3]), int(p[5]), int(p[4]) & 1)] = float(p[7])
    return out


def _decoded(capture: str, usb_name: str) -> tuple[dict, list]:
    hits, syncs = {}, []
    after_skip: dict[int, bool] = {}  # LH2: the channel's last accepted sync came after missed ones
    for ev in decode_capture(DATA / capture):
        if ev.device.codename != usb_name:
            continue
        e = ev.event
        if isinstance(e, Hit):
            hits[(e.channel, e.sensor, e.timecode, e.plane)] = e.angle
            if after_skip.get(e.channel):
                AFTER_SKIP.add((e.channel, e.sensor, e.timecode, e.plane))
        elif isinstance(e, Sync):
            syncs.append(e)
            if e.revolutions is not None:
                after_skip[e.channel] = e.revolutions > 1
    return hits, syncs


#: LH2 hits whose sync followed missed revolutions: libsurvive takes the rotor period from the last
#: revolution as if the missed ones had the nominal rate's whole ticks (src/survive_process_gen2.c,
#: `time_delta -= predicted_time * skipped_syncs`), lvmd from the span over its revolutions
#: (lighthouse_timing.Gen2Timing.sync); those angles differ by up to (skipped × < 1 tick) / period
AFTER_SKIP: set = set()


CASES = {
    "lh2": ("lh2_test_cal.pcap.gz", "lh2_test_cal.ref.rec.gz", "B", 2, 19_303, 5e-7),
    "lh1": ("index-lhv1.pcap.gz", "index-lhv1.ref.rec.gz", "A", 1, 12_769, 5e-7 + 1e-12),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_hit_libsurvive_found_with_its_angle(case):
    capture, ref_name, kind, gen, n_ref, printed = CASES[case]
    ref = _reference(ref_name, kind)
    mine, _ = _decoded(capture, "T2")
    assert len(ref) == n_ref
    first = min(k[2] for k in ref)
    mine_after = {k: v for k, v in mine.items() if k[2] >= first}
    found = set(ref) & set(mine)
    assert len(found) / len(ref) >= 0.97
    assert len(set(mine_after) - set(ref)) / len(mine_after) <= 0.03
    d = np.array([abs(mine[k] - ref[k]) for k in found])
    assert np.median(d) <= 20e-6 and np.percentile(d, 99) <= 200e-6
    # beyond the goals: the same hits, and each angle as libsurvive printed it
    assert found == set(ref) and set(mine_after) == set(ref)
    tol = np.maximum(printed, 5e-7 * np.abs([ref[k] for k in found])) if kind == "B" else printed
    differ = {k for k, dk, tk in zip(found, d, np.broadcast_to(tol, d.shape), strict=True) if dk > tk}
    assert differ <= AFTER_SKIP and len(differ) <= 1e-3 * len(found), (len(differ), len(AFTER_SKIP))
    # a tick is 2π/48e6 of a revolution's time over its period: ≈ 6.5 µrad; at most 10 missed
    assert np.all(d <= np.broadcast_to(tol, d.shape) + 10 * 6.6e-6)
    per_station = Counter((k[0], k[3]) for k in found)
    assert len(per_station) == 4  # two base stations × two planes, numbered as libsurvive numbers them


def test_lh2_syncs_are_libsurvives_y_lines():
    ref = []
    with gzip.open(DATA / "lh2_test_cal.ref.rec.gz", "rt", errors="replace") as f:
        for line in f:
            p = line.split()
            if len(p) == 7 and p[1:3] == ["T20", "Y"]:
                ref.append((int(p[3]), int(p[4]), int(p[5])))
    _, syncs = _decoded("lh2_test_cal.pcap.gz", "T2")
    assert [(s.channel, s.timecode, s.ootx) for s in syncs] == ref


#: what libsurvive printed of the base stations: `Got OOTX packet` / `LH_POSE` ids, `LH_UP` (LH1)
OOTX_EXPECTED = {
    "lh2": {6: (0xA4DBC8A4, None), 10: (0xDADD6923, None)},
    "lh1": {0: (0x084071D2, (10, 127, 2)), 1: (0x925017E7, (0, 127, 2))},
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_ootx_decoded_from_the_captures_bits(case):
    capture, *_ = CASES[case]
    _, syncs = _decoded(capture, "T2")
    decoders: dict[int, OotxDecoder] = {}
    infos = {}
    for s in syncs:
        if s.gen == 2 and s.revolutions is None:
            continue  # a rejected sync carries no bit
        d = decoders.setdefault(s.channel, OotxDecoder())
        for _ in range(max((s.revolutions or 1) - 1, 0)):
            d.push(-1)
        payload = d.push(s.ootx)
        if payload is not None:
            infos.setdefault(s.channel, parse_payload(payload))
    assert set(infos) == set(OOTX_EXPECTED[case])
    for ch, (bsid, up) in OOTX_EXPECTED[case].items():
        info = infos[ch]
        assert info.id == bsid and info.gen == CASES[case][3]
        if up is not None:
            assert info.accel == up
        if info.gen == 2:
            assert info.channel == ch
        for axis in info.axes:  # factory calibrations are small corrections
            assert abs(axis.phase) < 0.1 and abs(axis.tilt) < 0.1 and abs(axis.curve) < 0.5
    assert all(d.stats["bad_crcs"] == 0 for d in decoders.values())


def test_a_cut_capture_keeps_every_hit_before_the_cut(tmp_path):
    whole = gzip.decompress((DATA / "lh2_test_cal.pcap.gz").read_bytes())
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(whole[: len(whole) // 2])
    (tmp_path / "cut.pcap.usbdevs").write_text((DATA / "lh2_test_cal.pcap.gz.usbdevs").read_text())
    errors: list[str] = []
    hits = {(e.event.channel, e.event.sensor, e.event.timecode, e.event.plane): e.event.angle
            for e in decode_capture(cut, errors=errors) if isinstance(e.event, Hit)}  # fmt: skip
    ref = _reference("lh2_test_cal.ref.rec.gz", "B")
    assert len(errors) == 1 and "record" in errors[0] and "cut.pcap" in errors[0]
    assert 0.3 * len(ref) < len(hits) < 0.7 * len(ref) and set(hits) <= set(ref)
