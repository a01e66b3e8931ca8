"""Seed 003 eq. 8's guidance counters against the paper's Table 1 (reconstructed in the digest
§4.4 from its self-consistent m/dof columns; a11/s1.1 read as measured, erratum noted there)."""

from __future__ import annotations

import pytest

from lvmd.calibration.guidance import Guidance

# per acquisition: which (sensor, target) pairs were measured (✓ in Table 1)
CAMS = ("s1.1", "s1.2", "s1.3")
TABLE1 = [
    # s1.1 T1,T2  s1.2 T1,T2  s1.3 T1,T2  s2.1 T3  s2.2 T3  s3.1 T4
    (1, 1, 1, 1, 0, 0, 1, 1, 1),
    (1, 0, 1, 1, 1, 1, 1, 1, 1),
    (0, 1, 0, 1, 0, 1, 1, 1, 1),
    (1, 1, 1, 1, 1, 1, 0, 0, 1),
    (1, 1, 1, 1, 1, 1, 1, 1, 0),
    (0, 0, 0, 0, 0, 0, 1, 1, 1),
    (1, 0, 1, 0, 1, 1, 1, 1, 1),
    (1, 1, 1, 1, 0, 0, 1, 1, 1),
    (1, 1, 1, 1, 1, 1, 1, 1, 0),
    (1, 1, 1, 1, 1, 1, 0, 0, 1),
    (1, 1, 0, 0, 0, 0, 1, 1, 1),
    (1, 1, 1, 0, 1, 0, 1, 1, 1),
]
# the paper's cumulative m after a12 (digest §4.4 and §6.6)
FINAL = {"s1.1": 38, "s1.2": 34, "s1.3": 28, "s2.1": 10, "s2.2": 20, "s3.1": 20}


def _guidance() -> Guidance:
    return Guidance({"s1.1": "angles", "s1.2": "angles", "s1.3": "angles", "s2.1": "distance",
                     "s2.2": "angles", "s3.1": "angles"})


def _acquire(g: Guidance, row) -> None:
    for k, cam in enumerate(CAMS):
        for j in range(2):
            if row[2 * k + j]:
                g.add(cam, 2)
    if row[6]:
        g.add("s2.1", 1)
    if row[7]:
        g.add("s2.2", 2)
    if row[8]:
        g.add("s3.1", 2)


def test_table_1_replayed_gives_the_papers_counters_and_a7_first():
    g = _guidance()
    first = None
    for a, row in enumerate(TABLE1, start=1):
        _acquire(g, row)
        if first is None and g.determined():
            first = a
    assert first == 7                      # "by the end of the seventh acquisition (a_7)"
    assert dict(g.m) == FINAL
    assert g.ratio("s1.1") == pytest.approx(38 / 6) and g.ratio("s2.1") == pytest.approx(10 / 3)
    assert "every sensor has enough" in g.line()


def test_after_a6_three_sensors_are_still_short():
    g = _guidance()
    for row in TABLE1[:6]:
        _acquire(g, row)
    assert g.missing() == ["s2.1", "s2.2", "s3.1"]          # all at 1.67 (digest §4.4)
    assert all(g.ratio(s) == pytest.approx(5 / 3) for s in g.missing())
