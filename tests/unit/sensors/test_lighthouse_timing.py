"""lvmd/sensors/lighthouse_timing.py: a receiver's times → sweep angles, on syncs and hits built by
hand (the captures' agreement with libsurvive is tests/unit/drivers/test_lighthouse_decode.py)."""

from __future__ import annotations

import math

import numpy as np

from lvmd.sensors.lighthouse_timing import PLANE_OFFSET, Gen1Timing, Gen2Timing

PERIOD = 947_000  # channel 4's rotor in whole ticks (the nominal rate gives 946,999.6)


def _hit_ticks(angle: float, plane: int) -> int:
    return round((angle + PLANE_OFFSET[plane]) / (2 * math.pi) * PERIOD)


def test_lh2_angles_stay_exact_over_missed_syncs():
    """Hits of revolutions whose sync was missed are referred to the last one by whole periods;
    the period is the span over its revolutions, so three missed syncs cost nothing (taking the
    last revolution as span − 3 nominal periods would put each angle 3 ticks, 20 µrad, off)."""
    g = Gen2Timing()
    t0, angle = 1_000_000, 0.3
    kept = [0, 1, 5, 6, 7]  # syncs 2, 3, 4 missed
    errors = []
    for k in range(8):
        sync = t0 + k * PERIOD
        if k in kept:
            g.sync(4, sync)
        for plane in (0, 1):
            a = g.hit(4, 0, sync + _hit_ticks(angle, plane))
            assert a is not None and a.plane == plane
            errors.append(a.angle - angle)
    assert np.max(np.abs(errors)) < 2 * math.pi / PERIOD  # one tick: the hits' own rounding
    assert g.channels[4].period == PERIOD


def test_lh2_a_sync_off_by_its_24_bits_window_is_rejected():
    g = Gen2Timing()
    g.sync(4, 5_000_000)
    g.sync(4, 5_000_000 + PERIOD)
    assert g.sync(4, 5_000_000 + 2 * PERIOD + (1 << 24)) is None  # 17.7 revolutions: not whole
    assert g.counters["syncs_rejected"] == 1 and g.channels[4].last_sync == 0  # more than 10 missed: reset


def test_lh1_sweeps_in_slots_whose_flashes_were_missed_are_predicted_and_flagged():
    """Two stations, flashes 20,000 ticks apart; station 0 sweeps X. Then a slot with no flash
    seen: its sweeper is station 0's Y (the cycle's next), placed a slot after station 0's flash."""
    g = Gen1Timing()
    slot, t = 400_000, 10_000_000
    for s in range(4):  # four slots of the cycle, every flash seen: 0 X, 0 Y, 1 X, 1 Y
        codes = [(4, 0), (5, 1), (0, 4), (1, 5)][s]  # (station 1's code, station 0's): SKIP = 4
        g.pulse(0, t + s * slot, 3000 + 500 * codes[0])
        g.pulse(0, t + s * slot + 20_000, 3000 + 500 * codes[1])
        out = g.pulse(1, t + s * slot + 200_000, 200)
    # slot 4 (station 0's X again): flashes missed, a sweep pulse at 150,000 ticks into it
    t4 = t + 4 * slot
    g.pulse(1, t4 + 20_000 + 150_000, 200)
    out = g.pulse(0, t4 + slot, 3000 + 500 * 4)  # slot 5's first flash closes the sweep
    hits = [e for e in out if hasattr(e, "angle")]
    assert len(hits) == 1 and hits[0].predicted and hits[0].channel == 0 and hits[0].plane == 0
    assert abs(hits[0].angle - math.pi * ((150_000 + 100) / slot - 0.5)) < 1e-9
    assert g.counters["slots_predicted"] == 1


def test_lh2_a_sync_within_2_percent_but_not_whole_periods_is_rejected():
    """libsurvive's test alone accepts a last revolution within 1 Hz (≈ 19,000 ticks); one 300 ticks
    off would then give every later angle an error growing to 2π·300/947,000 = 2 mrad."""
    g = Gen2Timing()
    for k in range(3):
        g.sync(4, 1_000_000 + k * PERIOD)
    assert g.sync(4, 1_000_000 + 5 * PERIOD + 300) is None and g.channels[4].period == PERIOD
    assert g.sync(4, 1_000_000 + 6 * PERIOD + 3) == 4  # a jitter of a few ticks is a sync


def test_lh2_with_no_period_yet_a_span_of_more_than_ten_revolutions_starts_again():
    """Channel 0 (959,000 ticks): a time two 24-bit windows off (2^25 ticks, 34.99 revolutions)
    passes libsurvive's 1 Hz test of the last revolution; with no period to check it against,
    lvmd starts again from it rather than take a period 290 ticks off."""
    g = Gen2Timing()
    g.sync(0, 3_000_000)
    assert g.sync(0, 3_000_000 + (1 << 25)) == 0 and g.channels[0].period == 0
    assert g.counters["syncs_restarted"] == 1
    assert g.sync(0, 3_000_000 + (1 << 25) + 959_000) == 1 and g.channels[0].period == 959_000
