"""Seed 000's conclusions reproduced by simulation with its §5 set-ups (values in
docs/validation.md): (i) laser trackers only: cooperative ≈ competitive; (ii) triangulation +
multilateration: cooperative at least as good as competitive in ≥ 90 % of layouts; (iii) systems
that cannot localise alone: cooperative localises, competitive cannot use them.

σ of eq. 37/39 is read as σ_d = 2.5 µm/m·d (the paper's "2.5·d·10⁻³" with d in m and σ in mm;
with d in mm it would be 0.25 % of the range, implausible for a tracker) and angles in degrees:
σ_θ = σ_φ = 8·10⁻⁴° (trackers), 3·10⁻³° (cameras)."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.fusion.gls import competitive, solve
from sims.networks import observe, random_sensors

LT_SIG = ((0.0, 2.5e-6), np.radians(8e-4))
CAM_SIG = np.radians(3e-3)


def _fuse_both(b, systems):
    """Cooperative solution, competitive positions and the number of systems used."""
    x, _, _, used, _ = competitive(b, systems)
    return solve(b), x, used


def test_i_laser_trackers_cooperative_equals_competitive():
    rng = np.random.default_rng(37)
    rel = []
    for n_lt in (2, 4, 7, 10):
        for _ in range(8):
            lts = random_sensors(rng, n_lt, "hybrid", room=20.0, height=(1.0, 2.0))
            X = np.column_stack([rng.uniform(0, 20, 300), rng.uniform(0, 20, 300), rng.uniform(0, 3, 300)])
            b = observe(rng, [lts], X, *LT_SIG)
            coop, comp, used = _fuse_both(b, [{"h": [k]} for k in range(n_lt)])
            assert coop.ok.all() and (used == n_lt).all()
            e_coop = np.linalg.norm(coop.x - X, axis=1).mean()
            e_comp = np.linalg.norm(comp - X, axis=1).mean()
            rel.append(abs(e_coop - e_comp) / e_coop)
    print(f"(i) max relative difference of mean errors over layouts: {max(rel):.4f}")
    assert max(rel) < 0.03


@pytest.mark.slow  # a Monte Carlo honesty check: the fast layer leaves it to the whole suite
def test_ii_triangulation_plus_multilateration():
    rng = np.random.default_rng(39)
    wins = strictly = total = 0
    for n_a in (4, 7, 10):
        for n_d in (4, 7, 10):
            for _ in range(6):
                cams = random_sensors(rng, n_a, "angles", room=20.0, height=(2.0, 3.0))
                dist = random_sensors(rng, n_d, "distance", room=20.0, height=(1.0, 2.0))
                # points below every distance sensor, so multilateration alone has a unique side
                X = np.column_stack([rng.uniform(2, 18, 200), rng.uniform(2, 18, 200), rng.uniform(0, 0.9, 200)])
                b = observe(rng, [cams, dist], X, LT_SIG[0], CAM_SIG)
                coop, comp, used = _fuse_both(b, [{"a": list(range(n_a))}, {"d": list(range(n_d))}])
                good = coop.ok & (used == 2)
                e_coop = np.linalg.norm(coop.x - X, axis=1)[good].mean()
                e_comp = np.linalg.norm(comp - X, axis=1)[good].mean()
                # "at least as good": where both systems localise well the two estimators are equally
                # efficient to first order and their mean errors agree to ~1e-5 relative, so a tie
                # is judged at 1e-3 (seed 000 Table 2 prints 4 digits of ~0.01 mm)
                wins += e_coop <= e_comp * (1 + 1e-3)
                strictly += e_coop < e_comp * (1 - 1e-3)
                total += 1
    print(f"(ii) cooperative at least as good in {wins}/{total} layouts, clearly better in {strictly}")
    assert wins >= 0.9 * total


def _lt_and_cameras(rng, n_cam, lt_kind):
    cams = random_sensors(rng, n_cam, "angles", room=6.0, height=(2.0, 3.0))
    # A distance-only instrument next to the camera (0.3 m away) so the camera's ray cuts its
    # sphere once in front of the camera; elsewhere one ray and one distance have two solutions
    # and the engine says "ambiguous" (test_fusion_gls.py::test_one_ray_and_one_distance).
    at = cams["pos"][0] + [0.3, 0.0, 0.0] if lt_kind == "distance" and n_cam == 1 else [0.0, 0.0, 1.5]
    lt = {"kind": lt_kind, "pos": np.array([at]), "R": np.eye(3)[None]}
    return lt, cams


@pytest.mark.parametrize("label, n_cam, lt_kind", [
    ("LT + 1C", 1, "hybrid"), ("LT + 2C", 2, "hybrid"),
    ("interferometer + 1C", 1, "distance"), ("distance-only LT + 2C", 2, "distance")])
def test_iii_systems_that_cannot_localise_alone(label, n_cam, lt_kind):
    rng = np.random.default_rng(41 + n_cam)
    lt, cams = _lt_and_cameras(rng, n_cam, lt_kind)
    X = np.column_stack([rng.uniform(1, 5, 200), rng.uniform(1, 5, 200), rng.uniform(0.2, 1.2, 200)])
    b = observe(rng, [lt, cams], X, LT_SIG[0], CAM_SIG)
    lt_sys = {"h": [0]} if lt_kind == "hybrid" else {"d": [0]}
    coop = solve(b)
    alone = [solve(b.restricted(**lt_sys)), solve(b.restricted(a=list(range(n_cam))))]
    # cooperative localises every point from all sensors together
    assert coop.ok.mean() > 0.97, (label, np.unique(coop.status, return_counts=True))
    e = np.linalg.norm(coop.x - X, axis=1)[coop.ok]
    assert np.median(e) < 1e-3
    lt_alone, cams_alone = alone[0].ok.mean(), alone[1].ok.mean()
    if lt_kind == "distance":
        assert lt_alone == 0.0           # an interferometer alone gives one distance
    if n_cam == 1:
        assert cams_alone == 0.0         # a single camera alone gives one ray
    if lt_kind == "distance" and n_cam == 1:
        # neither system localises: competitive fusion has nothing to combine
        assert not np.any(alone[0].ok | alone[1].ok)
    print(f"(iii) {label}: cooperative {coop.ok.mean():.0%}, LT alone {lt_alone:.0%}, cameras alone {cams_alone:.0%}")
