"""Issue 34 item 6: the workshop demo's probe tips, watched from outside against the simulator's
truth (benchmarks/demo_verdicts.py: `lvmd sim --scenario workshop` and `lvmd run` on its site as
written, separate processes, zenoh on a free loopback port). The probe moves most of the time; the
scenario's site tracks it (dynamic mode), and the goal is ≥ 80 % of the tips accepted and ≥ 90 % of
the accepted inside their 3σ ellipsoid, while it moves too. (Epoch mode accepted 17.9 %, none while
moving.)"""

from __future__ import annotations

import json
import subprocess
import sys

from tests.support import ROOT


def test_the_workshop_demo_accepts_its_moving_tips_inside_their_ellipsoids(tmp_path):
    out = tmp_path / "verdicts.json"
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "demo_verdicts.py"), "--scenario", "workshop",
                          "--seconds", "20", "--json", str(out)], capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stdout + res.stderr
    r = json.loads(out.read_text())
    assert r["fusion"]["targets"] == {"A": "dynamic", "B": "dynamic"}, r["fusion"]
    a, moving = r["all"], r["moving"]
    assert a["tips"] >= 50 and moving["tips"] >= 20, r  # 5 tips/s, the probe moving most of the time
    assert a["accepted_share"] >= 0.8, a
    assert a["inside_3sigma_share"] >= 0.9, a
    assert moving["accepted_share"] >= 0.8 and moving["inside_3sigma_share"] >= 0.9, moving
