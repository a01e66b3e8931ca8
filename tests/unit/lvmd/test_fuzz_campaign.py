"""A short budget of the fuzz campaign (scripts/fuzz.py, issue 16 §4) on every parser in CI: the
full campaign (10⁶ inputs per parser) is run by hand and its figures are in docs/validation.md."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.support import ROOT


@pytest.mark.slow  # every parser's campaign in a process of its own (15 s)
def test_every_parser_survives_a_short_campaign(tmp_path):
    out = tmp_path / "fuzz.json"
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "fuzz.py"), "--frames", "4000", "--parser", "all",
                          "--seed", "16", "--json", str(out)], capture_output=True, text=True, timeout=300)
    reports = json.loads(out.read_text())
    assert res.returncode == 0, res.stdout
    names = {r["parser"] for r in reports}
    assert {"cricket", "geocom", "emscon", "cia410", "mm7", "rlat-can", "wiimote", "pixart-serial",
            "lvm.obs", "lvm.point", "site", "lvm.rec"} <= names
    for r in reports:
        assert r["inputs"] == 4000 and not r["exceptions"] and not r["hangs"] and not r["non_finite_observations"], r
    # the mutations reach the converters: real observations come out of the device parsers
    assert all(r["observations"] > 0 for r in reports if r["parser"] in ("cricket", "emscon", "cia410", "wiimote"))
