"""Issue 31: receivers behind a Watchman radio, and the first-generation wired tracker, in real
captures of jdavidberger/libsurvive-extras-data (tests/data/lighthouse, MIT), against libsurvive's
decode of the same bytes (made here: tests/data/lighthouse/README.md says how).

- WM1-wand: Lighthouse 1, a Vive wand through a Watchman dongle, a 2018 tracker and a Vive
  headset on USB. Goals as test_lighthouse_decode's: ≥ 97 % of libsurvive's hits found by
  (base station, photodiode, timecode, plane), ≤ 3 % of lvmd's absent from them, |Δangle| median
  ≤ 20 µrad, 99th percentile ≤ 200 µrad; the wand's pulses and IMU samples are libsurvive's, one
  for one.
- tracker-gen1-wired-buttons: the first-generation tracker (28de:2022, report 0x21). libsurvive
  decodes its pulses and IMU but no angle (no OOTX frame in 4.8 s); the capture is corrupt 4,436
  records in, which libsurvive also stops at.
- tracker-cal-attempt: Lighthouse 2 (four base stations), a 2018 tracker through a dongle.
  libsurvive at the reference commit decodes nothing of it; the capture's `.json` holds what
  libsurvive stored in the session that recorded it: the four base stations' OOTX ids and factory
  calibrations, which lvmd must decode from the radio's bits."""

from __future__ import annotations

import gzip
import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from drivers.lighthouse_capture import decode_capture
from drivers.lighthouse_receiver import Hit, Imu, Sync
from lvmd.sensors.lighthouse_timing import CHANNEL_HZ, TICK_HZ
from lvmd.sensors.ootx import OotxDecoder, parse_payload

DATA = Path(__file__).resolve().parents[2] / "data" / "lighthouse"
WAND = "WM1-wand.pcap.gz"


def _reference(name: str, codename: str) -> dict[str, list]:
    """libsurvive's lines of one device: A (LH1 angles), C (pulses), i (IMU samples)."""
    out: dict[str, list] = {"A": [], "C": [], "i": []}
    with gzip.open(DATA / name, "rt", errors="replace") as f:
        for line in f:
            p = line.split()
            if len(p) < 3 or p[1] != codename:
                continue
            if p[2] == "A" and len(p) == 9:
                out["A"].append(((int(p[8]), int(p[3]), int(p[5]), int(p[4]) & 1), float(p[7])))
            elif p[2] == "C" and len(p) == 6:
                out["C"].append((int(p[3]), int(p[4]), int(p[5])))
            elif p[2] == "i" and len(p) >= 11:
                out["i"].append((int(p[4]), tuple(int(float(v)) for v in p[5:11])))
    return out


def _decode(capture: str) -> tuple[dict[int, tuple[dict, list]], dict[int, list], list[str]]:
    """One pass over a capture: each device's (hits, IMU samples) and the pulses its receiver was
    fed, by USB address, and the capture's errors."""
    from drivers import lighthouse_receiver

    fed: dict[int, list] = {}
    original = lighthouse_receiver.Receiver._pulses

    def spy(self, pulses):
        fed.setdefault(id(self), []).extend((p.sensor, p.timecode, p.length) for p in pulses)
        return original(self, pulses)

    lighthouse_receiver.Receiver._pulses = spy  # type: ignore[method-assign]
    per: dict[int, tuple[dict, list]] = {}
    receivers: dict[int, int] = {}
    errors: list[str] = []
    try:
        for ev in decode_capture(DATA / capture, errors=errors):
            hits, imu = per.setdefault(ev.device.address, ({}, []))
            receivers[ev.device.address] = id(ev.device.receiver)
            if isinstance(ev.event, Hit):
                e = ev.event
                hits[(e.channel, e.sensor, e.timecode, e.plane)] = e.angle
            elif isinstance(ev.event, Imu):
                s = ev.event.sample
                imu.append((s.timecode, (*s.accel, *s.gyro)))
    finally:
        lighthouse_receiver.Receiver._pulses = original  # type: ignore[method-assign]
    return per, {a: fed.get(r, []) for a, r in receivers.items()}, errors


@pytest.fixture(scope="module")
def wand_capture() -> tuple[dict[int, tuple[dict, list]], dict[int, list]]:
    per, pulses, errors = _decode(WAND)
    assert not errors
    return per, pulses


@pytest.mark.parametrize("codename,address", [("WM1", 92), ("T20", 95), ("HMD", 89)])
def test_lighthouse_1_hits_of_the_wand_tracker_and_headset_are_libsurvives(wand_capture, codename, address):
    ref = dict(_reference("WM1-wand.ref.rec.gz", codename)["A"])
    mine = wand_capture[0][address][0]
    first = min(k[2] for k in ref)
    after = {k for k in mine if k[2] >= first}
    found = set(ref) & set(mine)
    assert len(found) / len(ref) >= 0.97
    assert len(after - set(ref)) / len(after) <= 0.03
    d = np.array([abs(mine[k] - ref[k]) for k in found])
    assert np.median(d) <= 20e-6 and np.percentile(d, 99) <= 200e-6
    assert len(Counter((k[0], k[3]) for k in found)) == 4  # two stations × two sweeps, libsurvive's numbers
    print(f"{codename}: {len(found) / len(ref):.2%} of {len(ref)} found, {len(after - set(ref)) / len(after):.2%} "
          f"extra, |Δ| median {np.median(d) * 1e6:.2f} µrad, p99 {np.percentile(d, 99) * 1e6:.2f} µrad")  # fmt: skip


def test_the_wands_radio_pulses_and_imu_samples_are_libsurvives_one_for_one(wand_capture):
    ref = _reference("WM1-wand.ref.rec.gz", "WM1")
    pulses = wand_capture[1][92]
    # libsurvive records pulses once it has told Lighthouse 1 from 2: ours before that are first
    k = pulses.index(ref["C"][0])
    assert k < 20 and pulses[k:] == ref["C"]
    assert wand_capture[0][92][1] == ref["i"]


def test_first_generation_wired_tracker_pulses_and_imu_and_its_corrupt_end():
    ref = _reference("tracker-gen1-wired-buttons.ref.rec.gz", "TR0")
    per, pulses, errors = _decode("tracker-gen1-wired-buttons.pcap.gz")
    assert len(errors) == 1 and "record 4436" in errors[0]  # named; everything before it kept
    fed = pulses[13]
    k = fed.index(ref["C"][0])
    assert fed[k:] == ref["C"] and len(ref["C"]) == 3895
    assert per[13][1] == ref["i"]


def _libsurvive_session(name: str) -> dict[int, dict]:
    """The base stations libsurvive stored while recording a capture (its `.json`), by channel."""
    text = (DATA / name).read_text()
    out = {}
    for block in re.findall(r'"lighthouse\d+":\{(.*?)\n\}', text, re.S):
        doc = json.loads("{" + block.strip().rstrip(",") + "}")
        out[int(doc["mode"])] = doc
    return out


def test_lighthouse_2_through_a_dongle_decodes_the_four_stations_ootx():
    """OOTX ids and factory calibrations (libsurvive stores them with %f), and each channel's
    syncs a whole number of its rotor periods apart."""
    session = _libsurvive_session("tracker-cal-attempt.pcap.gz.json")
    decoders: dict[int, OotxDecoder] = {}
    infos, syncs, hits, accel = {}, {}, Counter(), []
    dev = None
    for ev in decode_capture(DATA / "tracker-cal-attempt.pcap.gz"):
        e, dev = ev.event, ev.device
        if isinstance(e, Sync) and e.revolutions is not None:
            syncs.setdefault(e.channel, []).append(e.timecode)
            d = decoders.setdefault(e.channel, OotxDecoder())
            for _ in range(max(e.revolutions - 1, 0)):
                d.push(-1)
            payload = d.push(e.ootx)
            if payload is not None:
                infos.setdefault(e.channel, parse_payload(payload))
        elif isinstance(e, Hit):
            hits[e.channel] += 1
        elif isinstance(e, Imu):
            accel.append(e.sample.accel)
    assert dev is not None and dev.receiver.config is not None
    assert set(infos) == set(session) == {0, 3, 7, 11}
    names = {"phase": "fcalphase", "tilt": "fcaltilt", "curve": "fcalcurve", "gibphase": "fcalgibpha",
             "gibmag": "fcalgibmag", "ogeephase": "fcalogeephase", "ogeemag": "fcalogeemag"}  # fmt: skip
    for ch, info in infos.items():
        assert info.id == int(session[ch]["id"]) & 0xFFFFFFFF and info.channel == ch
        for k, axis in enumerate(info.axes):
            for ours, theirs in names.items():
                assert abs(getattr(axis, ours) - float(session[ch][theirs][k])) <= 5e-7
    for ch, t in syncs.items():
        period = TICK_HZ / CHANNEL_HZ[ch]
        d = (np.diff(np.array(t, np.int64)) % (1 << 32)) / period
        assert np.all(np.abs(d - np.round(d)) < 0.01) and round(float(np.median(d))) == 1
    assert min(hits.values()) > 20_000
    g = np.median(np.linalg.norm(np.array(accel, float), axis=1)) * 2 / 8192  # counts → g
    assert abs(g - 1) < 0.02
    c = dev.receiver.counters
    assert c["radio_problems"] < 1e-3 * c["radio_packets"]
