"""T-EST-1 as a tool: `lvmd sigma` as a process, σ̂ from observations of reference positions (book
eqs. 6.10/6.21/6.31)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from scipy import stats

from lvmd.tables import dump_site_toml
from tests.support.sigma_data import SITE, TRUE, sigma_data


def test_sigma_hat_per_sensor_and_component_within_its_chi2_interval(tmp_path):
    obs, refs = sigma_data(np.random.default_rng(1))
    site = tmp_path / "site.toml"
    site.write_text(dump_site_toml(SITE))
    (tmp_path / "ref.jsonl").write_text(refs)
    r = subprocess.run([sys.executable, "-m", "lvmd.cli", "sigma", "--site", str(site), "--reference",
                        str(tmp_path / "ref.jsonl")], input=obs, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    art = json.loads(r.stdout)
    assert art["schema"] == "lvm.sigma/1" and art["skipped"]["no_reference"] == 0
    for sid, comps in TRUE.items():
        for comp, sigma in comps.items():
            st = art["sensors"][sid][comp]
            m = st["n"]
            assert m == 2000
            # M·σ̂²/σ² ~ χ²(M) for a zero-mean RMS: the 99.9 % interval
            lo, hi = (np.sqrt(stats.chi2.ppf(q, m) / m) * sigma for q in (0.0005, 0.9995))
            assert lo <= st["sigma_hat"] <= hi, (sid, comp, st)
            assert abs(st["mean"]) < 4 * sigma / np.sqrt(m)
            assert st["gof_p"] > 0.001
            assert art["site_sigma"][sid][comp] == round(st["sigma_hat"], 9)
    assert "us-1" in r.stderr and "sigma_hat" in r.stderr
