"""Book ch. 4 (digest book_ch4-5.md §4(d) tests 1–3): the probabilistic sensing model, grid-pitch
sizing with a brute-force 4-coverage check, the placement objectives, and the genetic optimiser."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lvmd.design.coverage import (
    CameraFrustum,
    ProbabilisticDisk,
    RangeCone,
    RotaryLaser,
    coverage_counts,
    fitness,
    o1,
    o2_point,
    o3_point,
    p_grid,
    p_max,
    square_grid,
)
from lvmd.design.placement import PlacementProblem, evaluate, optimise
from lvmd.geometry import rotation

DOWN = rotation(math.pi, 0.0, 0.0)


def test_1_probabilistic_disk_eq_4_1():
    m = ProbabilisticDisk(R=5.0, R_unc=1.0, alpha=0.5)
    assert m.p_of_r(3.9) == 1.0
    assert m.p_of_r(4.5) == pytest.approx(math.exp(-2.25), abs=1e-12) == pytest.approx(0.1054, abs=1e-4)
    assert m.p_of_r(6.01) == 0.0


def test_2_grid_pitch_and_brute_force_4_coverage():
    cone = RangeCone((0.0, 6.0), (40.0, 40.0), h_range=6.0)
    # the digest prints 1.1868 m; 2·tan 40°/√2 = 1.18667 m (its own r_h = 1.678 m gives 1.1866)
    assert p_max(2.0, math.radians(40)) == pytest.approx(1.18667, abs=1e-5)
    h_min, h_max = 1.0, 2.0
    book, robust = p_grid(cone, h_min, h_max)
    assert book == pytest.approx(robust)          # constant λ: p_MAX grows with h, the minimum is at h_MIN
    area, ceiling = (4.0, 4.0), 3.0
    for pitch, want_all in ((book, True), (1.01 * p_max(h_max, math.radians(40)), False)):
        C = square_grid(pitch, area, ceiling)
        R = np.repeat(DOWN[None], len(C), 0)
        for h in ((h_min, h_max) if want_all else (h_max,)):
            g = np.linspace(0.0, max(area), 81)
            X, Y = np.meshgrid(g, g, indexing="ij")
            P = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, ceiling - h)])
            P = P[(P[:, 0] <= (len(np.unique(C[:, 0])) - 1) * pitch) & (P[:, 1] <= (len(np.unique(C[:, 1])) - 1) * pitch)]
            n = coverage_counts(cone, C, R, P)
            if want_all:
                assert n.min() >= 4, (pitch, h, n.min())
            else:
                assert n.min() < 4


def test_3_objectives_eqs_4_6_to_4_12():
    assert o1(6, 10) == pytest.approx(0.4)
    assert o2_point(5, 3, 4) == pytest.approx(0.75) and o2_point(4, 6, 4) == 1.0 and o2_point(0, 0, 4) == 0.0
    assert o3_point(2, 3, 6) == pytest.approx(0.5) and o3_point(2, 7, 6) == 0.0
    assert fitness((0.4, 0.75, 0.5), (0.2, 0.5, 0.3)) == pytest.approx(0.2 * 0.4 + 0.5 * 0.75 + 0.3 * 0.5)
    assert o1(10, 10) == 0.0
    with pytest.raises(ValueError):
        fitness((1, 1, 1), (0.5, 0.5, 0.5))


def test_camera_and_rotary_laser_models():
    cam = CameraFrustum(half_h_deg=22.5, half_v_deg=15.0, f_px=1236.0, marker_m=0.016)
    assert cam.d_min == pytest.approx(0.05) and cam.d_max == pytest.approx(3.47, abs=0.01)   # book: 0.05–3.5 m
    C, R = np.zeros(3), np.eye(3)
    pts = np.array([[0, 0, 1.0], [0, 0, 4.0], [0.5, 0, 1.0], [0, 0.2, 1.0], [0, 0, -1.0]])
    assert cam.p(C, R, pts).tolist() == [1, 0, 0, 1, 0]
    rl = RotaryLaser(R=30.0, fan_deg=30.0)
    assert rl.p(C, R, np.array([[10, 0, 1.0], [-10, 5, -2.0], [5, 0, 5.0], [40, 0, 0]])).tolist() == [1, 1, 0, 0]


def test_genetic_placement_improves_the_fitness_and_covers_the_probe():
    rng = np.random.default_rng(3)
    cone = RangeCone((0.0, 6.0), (40.0, 40.0), h_range=6.0)
    A = np.column_stack([rng.uniform(0.8, 2.2, 12), rng.uniform(0.8, 2.2, 12), np.full(12, 1.5)])
    B = A - [0.0, 0.0, 0.45]
    problem = PlacementProblem(cone, np.array([[0, 3], [0, 3], [3.0, 3.0], [math.pi, math.pi], [-0.2, 0.2]]), A, B,
                               n_max=10, n_min=4)
    res = optimise(problem, rng, population=24, generations=250)
    first_best = res.history[0][0]
    assert res.best_ff >= first_best and res.best_ff > 0.6
    assert all(b2 >= b1 - 1e-12 for (b1, _), (b2, _) in zip(res.history, res.history[1:]))   # steady state
    assert res.objectives[1] > 0.9            # the probe's receivers are 4-covered almost everywhere
    f, _ = evaluate(problem, res.best)
    assert f == pytest.approx(res.best_ff)
