"""The solver returns the minimum the data prefer, on networks lvmd's own scenarios never make.

Random distance-only networks (4–8 sensors at 0.3–4 m, boresights in random directions, σ_d
0.2 mm, targets anywhere in the room): an independent maximum-likelihood solve (scipy's
least_squares started at the truth) bounds the global minimum's χ² from above, so a solution of
lvmd whose χ² exceeds it by more than the equal-fit margin is a wrong basin (issue 16 §1).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.stats import binom, chi2

from lvmd.fusion.candidates import EQUAL_FIT_DCHI2
from lvmd.fusion.distances import solve_distances
from lvmd.fusion.multilateration import DistanceBatch, network_frame

SIGMA = 2e-4


def random_networks(rng, B: int, n_range=(4, 8), planar_noise: float | None = None):
    """B epochs, each its own network: sensors in a 10 × 10 m room at 0.3–4 m (or on a plane
    z = 2 m ± planar_noise), boresights uniformly random, one target in the room."""
    N = n_range[1]
    anchors, mask = np.zeros((B, N, 3)), np.zeros((B, N), bool)
    front, X = np.zeros((B, N, 3)), np.zeros((B, 3))
    for i in range(B):
        n = int(rng.integers(n_range[0], n_range[1] + 1))
        anchors[i, :n, :2] = rng.uniform(0, 10, (n, 2))
        if planar_noise is None:
            anchors[i, :n, 2] = rng.uniform(0.3, 4.0, n)
        else:
            anchors[i, :n, 2] = 2.0 + rng.normal(0, planar_noise, n)
        f = rng.normal(size=(n, 3))
        front[i, :n] = f / np.linalg.norm(f, axis=1, keepdims=True)
        mask[i, :n] = True
        X[i] = rng.uniform([0, 0, 0], [10, 10, 3])
    d = np.linalg.norm(anchors - X[:, None], axis=-1) + rng.normal(0, SIGMA, (B, N))
    return DistanceBatch(anchors, np.where(mask, d, 1.0), np.full((B, N), SIGMA), mask, front), X


def reference_chi2(batch: DistanceBatch, X: np.ndarray) -> np.ndarray:
    """χ² of the ML solution found by scipy from the truth: an upper bound of the global minimum."""
    out = np.empty(len(X))
    for i in range(len(X)):
        m = batch.mask[i]
        a, d = batch.anchors[i, m], batch.d[i, m]
        r = least_squares(lambda x: (d - np.linalg.norm(x - a, axis=1)) / SIGMA, X[i], method="lm")
        out[i] = float(np.sum(r.fun**2))
    return out


def test_random_networks_reach_the_minimum_the_data_prefer():
    rng = np.random.default_rng(16)
    batch, X = random_networks(rng, 1500)
    sol = solve_distances(batch)
    ref = reference_chi2(batch, X)
    ok = sol.status == "ok"
    worse = ok & (sol.chi2 > ref + EQUAL_FIT_DCHI2)
    assert worse.sum() == 0, f"{worse.sum()} epochs in a worse minimum, e.g. χ² {sol.chi2[worse][:5]} vs {ref[worse][:5]}"
    # With every epoch at its ML minimum, the energy test fails at its nominal rate α = 5 %:
    # the count is binomial(n, 0.05); the bounds are its 0.1 % / 99.9 % quantiles.
    dof = batch.mask.sum(1) - 3
    fails = int((sol.chi2[ok] > chi2.isf(0.05, dof[ok])).sum())
    n = int(ok.sum())
    assert binom.ppf(0.001, n, 0.05) <= fails <= binom.ppf(0.999, n, 0.05), (fails, n)
    # Nothing is dropped silently: an epoch not ok is ambiguous (both sides fit) or unconverged.
    assert set(sol.status[~ok]) <= {"ambiguous", "not_converged"}
    assert (~ok).mean() < 0.01


def test_near_planar_networks_take_the_side_the_data_say():
    """Four to six sensors on a slightly uneven plane with random boresights: the start lifted to the
    side the summed boresights face is often the wrong one; the other side must win on χ²."""
    rng = np.random.default_rng(161)
    batch, X = random_networks(rng, 800, (4, 6), planar_noise=0.05)
    _, _, ratio = network_frame(batch)
    assert np.median(ratio) < 0.05
    sol = solve_distances(batch)
    ref = reference_chi2(batch, X)
    ok = sol.status == "ok"
    assert (ok & (sol.chi2 > ref + EQUAL_FIT_DCHI2)).sum() == 0
    # Where the mirror fits as well, the verdict is "ambiguous" rather than a coin toss.
    amb = sol.status == "ambiguous"
    assert amb.any() and (~ok & ~amb).sum() <= 0.01 * len(X)


def test_exact_plane_facing_down_keeps_the_point_below_without_ambiguity():
    """The MScMS-I ceiling: the mirror fits exactly as well; the boresights decide, no verdict change."""
    rng = np.random.default_rng(3)
    B, n = 500, 8
    anchors = np.concatenate([rng.uniform(0, 6, (B, n, 2)), np.full((B, n, 1), 3.0)], axis=2)
    X = np.column_stack([rng.uniform(0, 6, B), rng.uniform(0, 6, B), rng.uniform(0.2, 2.5, B)])
    d = np.linalg.norm(anchors - X[:, None], axis=-1) + rng.normal(0, 3e-3, (B, n))
    down = np.broadcast_to([0.0, 0.0, -1.0], (B, n, 3)).copy()
    sol = solve_distances(DistanceBatch(anchors, d, np.full((B, n), 3e-3), np.ones((B, n), bool), down))
    assert set(sol.status) == {"ok"}
    assert (sol.x[:, 2] < 3.0).all()
    assert np.percentile(np.linalg.norm(sol.x - X, axis=1), 99) < 0.05


@pytest.mark.parametrize("seed", [0, 1])
def test_multistart_escapes_a_wrong_basin(seed):
    """Started deliberately at the far side of a non-planar network, the first LM ends in a local
    minimum with χ² orders above its quantile; the multi-start must find the true one."""
    rng = np.random.default_rng(seed)
    batch, X = random_networks(rng, 200, (6, 8))
    centroid = (batch.anchors * batch.mask[..., None]).sum(1) / batch.mask.sum(1)[:, None]
    x0 = 2 * centroid - X + np.array([0.0, 0.0, 5.0])    # far away, on the other side
    sol = solve_distances(batch, x0=x0)
    ref = reference_chi2(batch, X)
    assert ((sol.status == "ok") & (sol.chi2 > ref + EQUAL_FIT_DCHI2)).sum() == 0


def test_a_point_the_data_put_behind_the_sensors_is_kept_and_reported_by_D1():
    """A ceiling a few cm uneven and a target above it: the data prefer the side behind the
    downward-facing beacons by far; the solver keeps it (no worse fit in front instead) and the
    operating-domain check (D1) reports every beacon."""
    import copy

    from lvmd.fusion.engine import fuse_epochs
    from lvmd.fusion.epochs import Epoch
    from lvmd.model import Observation
    from lvmd.site import parse_site
    from sims.cricket import mscms1_world, site_document

    world = mscms1_world(seed=1, clean=True)
    doc = copy.deepcopy(site_document(world, {l.device_id: "loop://" for l in world.listeners}))
    rng = np.random.default_rng(4)
    for s in doc["sensor"]:
        s["position"][2] += float(rng.uniform(-0.08, 0.08))
    site = parse_site(doc)
    X = np.array([3.0, 3.0, 4.2])                # 1.2 m above the ceiling
    obs = []
    for k, s in enumerate(list(site.sensors.values())[:8]):
        d = float(np.linalg.norm(X - s.position)) + float(rng.normal(0, 1e-4))
        obs.append(Observation(site.name, s.id, "X", 1_000_000_000, k + 1, "distance", {"d": d},
                               np.array([[1e-8]])))
    rep = fuse_epochs(site, [Epoch("X", ("X",), 1_000_000_000, obs)])[0]
    p = rep.points[0]
    assert np.linalg.norm(p.x - X) < 0.01, p.x
    d1 = next(c for c in p.checks if c.name == "operating_domain")
    assert not d1.passed and len(d1.offending) == 8
