"""T-EST-1 as a tool: σ̂ from observations of reference positions (book eqs. 6.10/6.21/6.31)."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import numpy as np
from scipy import stats

from lvmd.diagnostics.sigma_estimate import normality_gof
from lvmd.geometry import cartesian_to_spherical, rotation, to_local
from lvmd.model import Observation
from lvmd.site import dump_site_toml

SITE = {"site": {"name": "lab"},
        "sensor": [{"id": "us-1", "kind": "distance", "position": [0.0, 0.0, 3.0], "sigma": {"d": 0.01}},
                   {"id": "cam-1", "kind": "angles", "position": [5.0, 0.0, 1.0], "rotation": [0.0, 0.0, 2.5],
                    "sigma": {"theta": 1e-3, "phi": 1e-3}}]}
TRUE = {"us-1": {"d": 0.003}, "cam-1": {"theta": 2e-4, "phi": 3e-4}}


def _data(rng, m=2000, noise=lambda rng, s, n: rng.normal(0, s, n)):
    X = rng.uniform([0, 0, 0], [4, 4, 2], (m, 3))
    refs, obs = [], []
    for k, x in enumerate(X):
        t = 1_800_000_000_000_000_000 + k * 10_000_000
        refs.append(json.dumps({"schema": "lvm.point/1", "target": "A", "t_ns": t, "x": list(x)}))
        d = np.linalg.norm(x - [0, 0, 3.0])
        obs.append(Observation("lab", "us-1", "A", t + 300_000, k, "distance",
                               {"d": d + noise(rng, TRUE["us-1"]["d"], 1)[0]}, np.array([[1e-4]]), {}).to_json())
        _, th, ph = cartesian_to_spherical(to_local(rotation(0, 0, 2.5), np.array([5.0, 0, 1]), x))
        obs.append(Observation("lab", "cam-1", "A", t - 200_000, k, "angles",
                               {"theta": float(th) + noise(rng, 2e-4, 1)[0], "phi": float(ph) + noise(rng, 3e-4, 1)[0]},
                               np.eye(2) * 1e-6, {}).to_json())
    return "\n".join(obs) + "\n", "\n".join(refs) + "\n"


def test_sigma_hat_per_sensor_and_component_within_its_chi2_interval(tmp_path):
    obs, refs = _data(np.random.default_rng(1))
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


def test_the_normality_test_has_power_against_uniform_errors():
    rng = np.random.default_rng(2)
    assert normality_gof(rng.normal(0, 1, 2000))[2] > 0.001
    assert normality_gof(rng.uniform(-1, 1, 2000))[2] < 1e-6
    assert normality_gof(rng.normal(0, 1, 10)) is None


def test_observations_without_a_reference_are_counted_not_used():
    from lvmd.diagnostics.sigma_estimate import estimate
    from lvmd.site import parse_site
    obs, refs = _data(np.random.default_rng(3), m=50)
    art = estimate(parse_site(SITE), io.StringIO(obs + "not json\n"), io.StringIO(refs), max_dt_s=0.00025)
    assert art["skipped"]["no_reference"] == 50 and art["skipped"]["bad"] == 1   # the distances are 0.3 ms off
    assert art["sensors"]["cam-1"]["theta"]["n"] == 50 and "us-1" not in art["sensors"]
