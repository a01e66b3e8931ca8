"""Issue 34 item 3: the documented MScMS-I session (16 nodes, seed 7, procedure 3) ended "NOT
converged in 100 iteration(s)", s0 2.32. The averaged distances' first-order covariance claimed
some combinations known to 1e-5 of the largest σ, below the distances' own second-order term; kept,
they weighed up to 10⁵× their truth and the adjustment crawled. Dropped below 1e-6 λ_max
(lvmd.calibration.layout.PSEUDO_INVERSE_RTOL), procedure 3 converges within a few iterations and
its layout is nearer the truth; and what a failed global test means is said in words."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.calibration.evaluation import epsilon
from lvmd.calibration.mscms1 import Mscms1
from lvmd.cli.calibrate import _what_the_tests_say
from tests.support.mscms1_sessions import session


def _eps(res, truth) -> float:
    ks = sorted(res.positions)
    return epsilon(np.array([res.positions[k] for k in ks]), np.array([truth[k] for k in ks]))


@pytest.mark.parametrize("seed", [7, 1, 4])  # the three of five seeds that crawled to the limit
def test_procedure_3_converges_on_the_16_node_sessions(seed):
    s = session(16, seed=seed, method="mscms1-planar")
    res = Mscms1(s.site, s.plan, s.observations).solve()
    sol = res.solutions[-1]
    assert sol.converged and sol.iterations <= 20, (sol.iterations, sol.s0)
    assert sol.s0 < 1.5, sol.s0  # 1.51–2.33 at the limit, with the late-cycle errors in the data
    drawing = epsilon(np.array([s.site.sensors[k].position for k in sorted(res.positions)]),
                      np.array([s.truth[k] for k in sorted(res.positions)]))
    assert _eps(res, s.truth) < 0.2 * drawing, (_eps(res, s.truth), drawing)  # 3–4 mm against ≈ 40


def test_a_failed_global_test_and_an_iteration_limit_are_explained():
    rep = {"global_test": {"passed": False, "interval": [60.0, 115.0]}, "chi2": 124.0, "s0": 1.26, "outliers": 2,
           "converged": False, "iterations": 100}
    lines = _what_the_tests_say(rep)
    assert "failed high" in lines[0] and "1.26×" in lines[0] and "late-cycle" in lines[0]
    assert "iteration limit (100)" in lines[1]
    rep |= {"global_test": {"passed": True, "interval": [60.0, 115.0]}, "chi2": 80.0, "converged": True}
    assert _what_the_tests_say(rep) == []
    # data snooping set rows aside: the test is of all observations, with its own χ² (issue 31)
    rep |= {"global_test": {"passed": False, "interval": [11510.0, 12113.0], "chi2": 402567.0, "dof": 11810},
            "chi2": 9696.0, "s0": 1.17}
    assert "failed high" in _what_the_tests_say(rep)[0] and "5.84×" in _what_the_tests_say(rep)[0]
