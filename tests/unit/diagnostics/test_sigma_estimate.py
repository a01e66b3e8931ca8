"""T-EST-1 as a tool: σ̂ from observations of reference positions (book eqs. 6.10/6.21/6.31)."""

from __future__ import annotations

import io

import numpy as np

from lvmd.diagnostics.sigma_estimate import normality_gof
from tests.support.sigma_data import SITE, sigma_data


def test_the_normality_test_has_power_against_uniform_errors():
    rng = np.random.default_rng(2)
    assert normality_gof(rng.normal(0, 1, 2000))[2] > 0.001
    assert normality_gof(rng.uniform(-1, 1, 2000))[2] < 1e-6
    assert normality_gof(rng.normal(0, 1, 10)) is None


def test_observations_without_a_reference_are_counted_not_used():
    from lvmd.diagnostics.sigma_estimate import estimate
    from lvmd.site import parse_site
    obs, refs = sigma_data(np.random.default_rng(3), m=50)
    art = estimate(parse_site(SITE), io.StringIO(obs + "not json\n"), io.StringIO(refs), max_dt_s=0.00025)
    assert art["skipped"]["no_reference"] == 50 and art["skipped"]["bad"] == 1   # the distances are 0.3 ms off
    assert art["sensors"]["cam-1"]["theta"]["n"] == 50 and "us-1" not in art["sensors"]
