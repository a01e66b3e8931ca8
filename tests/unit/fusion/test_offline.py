"""The offline fusion of `lvmd fuse` and replay (lvmd.fusion.offline): points in input order across
batches (the command as a process: tests/e2e/test_fuse_cli.py)."""

from __future__ import annotations

from lvmd.model import FusedPoint
from sims.cricket import mscms1_world
from tests.support.pipeline import observations_from_world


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
