"""`lvmd fuse` (DESIGN.md §9) as a separate process: JSONL in, JSONL out, bad lines reported."""

from __future__ import annotations

import subprocess
import sys

from lvmd.model import FusedPoint
from lvmd.site import dump_site_toml
from sims.cricket import mscms1_world, site_document
from tests.sim_pipeline import observations_from_world


def test_fuse_stream_matches_truth_and_reports_bad_lines(tmp_path):
    world = mscms1_world(seed=5, clean=True)
    site, obs, _ = observations_from_world(world, 20.0)
    site_path = tmp_path / "site.toml"
    site_path.write_text(dump_site_toml(site_document(world, {l.device_id: "loop://" for l in world.listeners})))
    lines = [o.to_json() for o in obs]
    lines.insert(10, "{not json")
    lines.insert(20, lines[0].replace('"sensor":"us-', '"sensor":"nope-'))
    res = subprocess.run([sys.executable, "-m", "lvmd.cli", "fuse", "--site", str(site_path)],
                         input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr
    assert "line 11: " in res.stderr and "not valid JSON" in res.stderr
    assert "line 21: " in res.stderr and "not declared" in res.stderr
    points = [FusedPoint.from_json(l) for l in res.stdout.splitlines()]
    tips = [p for p in points if p.target == "V" and p.x is not None]
    assert len(tips) > 20
    assert [p.t_ns for p in points if p.target == "A"] == sorted(p.t_ns for p in points if p.target == "A")
    # the held-still start of the scenario: every accepted tip within 4σ radially of the truth
    import numpy as np
    first = world.motion.pose(0.0)
    still = [p for p in tips if p.t_ns < 7e9 and p.verdict == "accepted"]
    assert still
    for p in still:
        e = p.x - first.V
        assert e @ np.linalg.solve(p.cov, e) < 25.0


def test_fuse_help_and_clean_exit(tmp_path):
    res = subprocess.run([sys.executable, "-m", "lvmd.cli", "fuse", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "line number" in res.stdout
    res = subprocess.run([sys.executable, "-m", "lvmd.cli", "fuse", "--site", str(tmp_path / "none.toml")],
                         input="", capture_output=True, text=True)
    assert res.returncode == 2 and "cannot read" in res.stderr


def test_offline_order_across_batches(monkeypatch):
    """Output stays in input order when the stream is fused in several batched solves."""
    import io

    import lvmd.fusion.offline as offline
    world = mscms1_world(seed=6, clean=True)
    site, obs, _ = observations_from_world(world, 30.0)
    src = "\n".join(o.to_json() for o in obs) + "\n"
    whole, small = io.StringIO(), io.StringIO()
    offline.fuse_stream(site, io.StringIO(src), whole)
    monkeypatch.setattr(offline, "BATCH", 3)
    offline.fuse_stream(site, io.StringIO(src), small)
    a = [FusedPoint.from_json(l) for l in whole.getvalue().splitlines()]
    b = [FusedPoint.from_json(l) for l in small.getvalue().splitlines()]
    assert a and [(p.target, p.t_ns, p.verdict) for p in a] == [(p.target, p.t_ns, p.verdict) for p in b]
    # batch composition changes padding, hence rounding: the same points to far below a nanometre
    import numpy as np
    for p, q in zip(a, b):
        if p.x is not None:
            np.testing.assert_allclose(p.x, q.x, rtol=0, atol=1e-12)
            np.testing.assert_allclose(p.cov, q.cov, rtol=1e-6)
