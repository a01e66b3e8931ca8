"""Honest covariance: NEES of A, B and V over ≥ 2000 simulated epochs averages 3 (χ²(3) mean).

Tolerance 3 ± 0.2: the standard error of a mean of n χ²(3) values is √(6/n) ≈ 0.055 for n = 2000,
so ±0.2 is ±3.6 standard errors. Outliers (late cycles, reflections) are off; RF collisions stay.
"""

from __future__ import annotations

import numpy as np
import pytest

from sims.cricket import mscms1_world
from sims.world import ProbeMotion
from tests.support.pipeline import fused_reports, observations_from_world, still_truth


@pytest.fixture(scope="module")
def nees():
    # Many independent poses: hold 3 s, jump quickly (5 m/s) to the next one; moving epochs are skipped.
    world = mscms1_world(seed=11, clean=True, motion=ProbeMotion(seed=11, hold_s=3.0, speed=5.0, step_max=3.0))
    site, obs, _ = observations_from_world(world, 1300.0)
    out = {"A": [], "B": [], "V": []}
    for rep in fused_reports(site, obs):
        pose = still_truth(world, rep.epoch)
        if pose is None:
            continue
        for p in rep.points:
            if p.x is not None:  # every localised point, accepted or not: no selection on the error
                e = p.x - getattr(pose, p.target)
                out[p.target].append(float(e @ np.linalg.solve(p.cov, e)))
    return out


@pytest.mark.slow  # its fixture is a Monte Carlo of the whole chain (30 s)
@pytest.mark.parametrize("target", ["A", "B", "V"])
def test_mean_nees_is_three(nees, target):
    values = np.array(nees[target])
    assert len(values) >= 2000
    print(f"NEES {target}: n={len(values)} mean={values.mean():.3f}")
    assert abs(values.mean() - 3.0) <= 0.2


@pytest.mark.slow  # the same fixture
def test_tip_uncertainty_matches_book_order_of_magnitude(nees):
    """book §8.7.3: the expected overall tip uncertainty is of the order of 1 cm (U_V = 0.020 m)."""
    world = mscms1_world(seed=12, clean=True)
    site, obs, _ = observations_from_world(world, 60.0)
    U = [p.expanded_uncertainty() for r in fused_reports(site, obs) for p in r.points
         if p.target == "V" and p.x is not None]
    assert 0.003 < float(np.median(U)) < 0.03
