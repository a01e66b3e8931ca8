"""Bad input at rate (issue 16 §5): a peer floods `obs/us-01` of a running MScMS-I site with
malformed samples (empty, truncated, deep nesting, NaN, negative covariance, unknown sensor, random
bytes) as fast as one Python publisher can; `benchmarks/flood.py` runs it as separate processes
on a free loopback port and measures the three figures asserted here:
- reports are aggregated: at most a few diag events per second, not one per bad sample;
- the valid streams keep being fused during the flood;
- points come again within 1 s of the flood's end (no backlog of bad samples to drain)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.support import ROOT


@pytest.mark.e2e
def test_a_flood_of_bad_samples_neither_floods_the_reports_nor_stops_fusion(tmp_path):
    out = tmp_path / "flood.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "flood.py"), "--before", "4", "--seconds", "5",
                          "--after", "3", "--json", str(out)], capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stdout + res.stderr
    r = json.loads(out.read_text())
    sent, during = r["flood"]["sent"], r["during"]
    assert r["flood"]["rate_per_s"] > 5_000, r["flood"]      # a flood, or the test proves nothing
    # aggregated: per key and event at most the first report and the count of the rest each second
    assert during["diag_events"] < 30 * during["seconds"], during
    assert during["diag_events"] < sent / 100, (during, sent)
    # fused through the flood: at least half the quiet rate (mscms1: ≈ 6–7 points/s, 3 per epoch)
    assert r["before"]["points_per_s"] > 3, r["before"]
    assert during["points_per_s"] >= 0.5 * r["before"]["points_per_s"], (during, r["before"])
    assert r["first_point_after_s"] < 1.0, r
    # counted, not lost silently (zenoh itself drops part of a flood this fast before lvmd sees it)
    counters = r["fusion_counters"]
    counted = sum(counters.get(k, 0) for k in ("shed_malformed", "shed_quarantine", "bad_samples", "unknown_sensor"))
    assert counted > min(0.01 * sent, 10_000), counters
    assert counters.get("quarantined_keys", 0) >= 1, counters
