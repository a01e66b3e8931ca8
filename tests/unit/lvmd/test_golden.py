"""Golden-output regression (issue 5 item 6): every driver's recorded simulated session, replayed
through the drivers and fusion, must give the recorded expected points; twice, identically."""

from __future__ import annotations

import io
import json
import math

import pytest

from lvmd.record import recordings, replay
from tests.support import GOLDEN

SCENARIOS = sorted(p.name for p in GOLDEN.iterdir() if p.is_dir())
REL_TOL = 1e-9      # float round-off across BLAS builds; any real change is far larger


def _same(a, b, path="") -> list[str]:
    if isinstance(a, float) or isinstance(b, float):
        ok = isinstance(a, (int, float)) and isinstance(b, (int, float)) and \
            math.isclose(a, b, rel_tol=REL_TOL, abs_tol=1e-15)
        return [] if ok else [f"{path}: {a!r} != {b!r}"]
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return [f"{path}: keys {sorted(a)} != {sorted(b)}"]
        return [d for k in a for d in _same(a[k], b[k], f"{path}.{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: {len(a)} items != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _same(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def test_the_golden_sessions_cover_every_driver():
    import tomllib

    import drivers
    used = set()
    for name in SCENARIOS:
        site = tomllib.loads((GOLDEN / name / "site.toml").read_text())
        used |= {d["driver"] for d in site.get("device", [])} | {s["driver"] for s in site.get("sensor", [])
                                                                   if "driver" in s and "transport" in s}
        assert set(recordings(GOLDEN / name)) == {d["id"] for d in site["device"]}
    assert used == set(drivers.registry())


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_golden_recordings_are_plain_text_with_their_provenance(name):
    """Readable in a diff (issue 15 item 6): uncompressed lvm.rec/2, a text protocol's chunks as
    text, and a header saying device, driver, scenario, seed, date and lvmd version."""
    for dev, path in recordings(GOLDEN / name).items():
        assert path.name == f"{dev}.rec.jsonl", path
        lines = path.read_text(encoding="utf-8").splitlines()
        head = json.loads(lines[0])
        assert head["format"] == "lvm.rec/2" and head["device"] == dev
        assert {"driver", "date", "lvmd"} <= head.keys()
        assert head["provenance"]["scenario"] == name and head["provenance"]["seed"].isdigit()
        if head["driver"] in ("cricket", "geocom"):          # ASCII protocols
            chunks = [json.loads(x) for x in lines[1:] if '"ev":"rx"' in x]
            assert chunks and all("text" in c for c in chunks), dev


@pytest.mark.parametrize("name", SCENARIOS)
def test_replay_matches_the_golden_points_and_is_repeatable(name):
    outs = []
    for _ in range(2):
        buf = io.StringIO()
        summary = replay(str(GOLDEN / name), points_out=buf)
        outs.append(buf.getvalue())
    assert outs[0] == outs[1], "two replays of one recording differ"
    got = [json.loads(line) for line in outs[0].splitlines()]
    want = [json.loads(line) for line in (GOLDEN / name / "expected_points.jsonl").read_text().splitlines()]
    assert len(got) == len(want) > 0
    diffs = [d for k, (g, w) in enumerate(zip(got, want)) for d in _same(g, w, f"point {k}")]
    assert not diffs, "\n".join(diffs[:20])
    assert sum(v["observations"] for v in summary["devices"].values()) > 100
    assert any(p["verdict"] == "accepted" and p["x"] is not None for p in got)
