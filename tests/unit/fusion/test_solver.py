"""Multilateration, probe tip and diagnostics against the book's worked examples."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.diagnostics.checks import energy_check, probe_length_check, sigma_hat_zero_mean
from lvmd.fusion.distances import solve_distances
from lvmd.fusion.multilateration import DistanceBatch, gauss_newton_step
from lvmd.fusion.kalman import kernels
from lvmd.fusion.probe import joint_cov, probe_tip, tip_jacobian

# book Table 8.2: six distances from a Cricket to six ceiling devices (z = 2.5 m)
T82_XYZ = np.array([[1.5, 1.5, 2.5], [1.5, 2.5, 2.5], [2.5, 1.5, 2.5], [2.5, 2.5, 2.5], [3.5, 1.5, 2.5],
                    [3.5, 2.5, 2.5]])
T82_D = np.array([2.454, 3.010, 3.005, 3.474, 3.749, 4.127])
DOWN = np.array([0.0, 0.0, -1.0])


def probe_tip_independent(A, B, cov_A, cov_B, d_AV, d_AB, sigma_d_AV, sigma_d_AB):
    """The tracker's closed-form tip (lvmd.fusion.kalman.tip_of_tracks) for two still positions."""
    def state(x, cov):
        P = np.zeros((6, 6))
        P[:3, :3] = cov
        return np.concatenate([np.asarray(x, float), np.zeros(3)]), P

    (sA, PA), (sB, PB) = state(A, cov_A), state(B, cov_B)
    V, cov_V = np.empty(3), np.empty((3, 3))
    kernels().tip_of_tracks(sA, PA, 0.0, sB, PB, 0.0, 0.0, d_AV, d_AB, sigma_d_AV, sigma_d_AB, V, cov_V, np.empty(2))
    return V, cov_V


def batch(anchors, d, sigma=0.003, front=DOWN):
    n = len(d)
    return DistanceBatch(np.asarray(anchors, float)[None], np.asarray(d, float)[None], np.full((1, n), sigma),
                         np.ones((1, n), bool), None if front is None else np.tile(front, (1, n, 1)))


def test_T_LS_1_one_gauss_newton_step_from_origin():
    """book §8.5, eqs. 8.47–8.55 (the printed result is one step from X⁰ = 0, erratum E15)."""
    r = gauss_newton_step(T82_XYZ, T82_D, np.eye(6), np.zeros(3))
    A_book = [[-0.45750, -0.45750, -0.76249], [-0.39057, -0.65094, -0.65094], [-0.65094, -0.39057, -0.65094],
              [-0.57735, -0.57735, -0.57735], [-0.76835, -0.32929, -0.54882], [-0.70353, -0.50252, -0.50252]]
    np.testing.assert_allclose(r["A"], A_book, atol=5e-6)
    np.testing.assert_allclose(r["N"], [[2.20422, 1.65766, 2.13536], [1.65766, 1.47987, 1.79338],
                                        [2.13536, 1.79338, 2.31592]], atol=5e-6)
    np.testing.assert_allclose(r["T"], [2.95590, 2.43018, 3.07627], atol=5e-6)
    np.testing.assert_allclose(r["dx"], [0.4989, 0.5044, 0.4778], atol=5e-5)
    np.testing.assert_allclose(r["v"], [0.0014, -0.0036, 0.0028, 0.0011, -0.0054, 0.0034], atol=5e-5)
    assert r["s0"] == pytest.approx(0.004652, abs=5e-6)
    np.testing.assert_allclose(r["cov"], [[0.000092, -0.000004, -0.000082], [-0.000004, 0.000238, -0.000180],
                                          [-0.000082, -0.000180, 0.000224]], atol=1e-6)


def test_T_LS_1_converged_solution_below_the_ceiling():
    sol = solve_distances(batch(T82_XYZ, T82_D, sigma=1.0))
    assert sol.status[0] == "ok"
    np.testing.assert_allclose(sol.x[0], [0.498125, 0.487602, 0.500017], atol=2e-6)
    assert np.sqrt(sol.chi2[0] / 3) == pytest.approx(0.002851, abs=2e-6)
    # T-DOP-1: PDOP = √tr Q_X at the converged point (P = I, so Q_X = cov)
    assert np.sqrt(np.trace(sol.cov[0])) == pytest.approx(3.92, abs=0.01)


def test_T_DOP_1_at_origin():
    r = gauss_newton_step(T82_XYZ, T82_D, np.eye(6), np.zeros(3))
    assert np.sqrt(np.trace(r["Ninv"])) == pytest.approx(5.06, abs=0.01)


B6_BEACONS = [[0, 0, 3], [2, 0, 3], [0, 2, 3], [2, 2, 3], [1, 1, 3]]
B6_D = [2.25610, 2.42693, 2.16564, 2.34307, 1.81384]


def test_B6_mirror_solution_rejected():
    """book_ch1-3 B6: coplanar ceiling beacons; GN started above the plane would return the mirror
    (0.8, 1.1, 4.8); the solver must return the point in front of the beacons."""
    for x0 in (None, np.array([[1.0, 1.0, 4.0]])):
        sol = solve_distances(batch(B6_BEACONS, B6_D), x0=x0)
        np.testing.assert_allclose(sol.x[0], [0.8, 1.1, 1.2], atol=2e-5)
    # Beacons facing up (a floor network) put the point on the other side: the mirror is then right.
    sol = solve_distances(batch(B6_BEACONS, B6_D, front=np.array([0.0, 0.0, 1.0])))
    np.testing.assert_allclose(sol.x[0], [0.8, 1.1, 4.8], atol=2e-5)


def test_unobservable_and_degenerate_geometry():
    sol = solve_distances(batch(B6_BEACONS[:3], B6_D[:3]))
    assert sol.status[0] == "unobservable"
    collinear = [[0, 0, 3], [1, 0, 3], [2, 0, 3], [3, 0, 3], [4, 0, 3]]
    p = np.array([1.5, 1.0, 1.0])
    d = np.linalg.norm(np.array(collinear, float) - p, axis=1)
    assert solve_distances(batch(collinear, d)).status[0] == "degenerate"


def test_batched_equals_single():
    rng = np.random.default_rng(0)
    B, N = 200, 8
    anchors = np.concatenate([rng.uniform(0, 6, (B, N, 2)), np.full((B, N, 1), 3.0)], axis=2)
    truth = np.concatenate([rng.uniform(1, 5, (B, 2)), rng.uniform(0.5, 2, (B, 1))], axis=1)
    d = np.linalg.norm(anchors - truth[:, None], axis=-1) + rng.normal(0, 0.003, (B, N))
    mask = rng.random((B, N)) < 0.8
    mask[:, :4] = True
    bt = DistanceBatch(anchors, d, np.full((B, N), 0.003), mask, np.tile(DOWN, (B, N, 1)))
    sol = solve_distances(bt)
    for b in (0, 17, 199):
        one = solve_distances(DistanceBatch(anchors[b][mask[b]][None], d[b][mask[b]][None],
                                            np.full((1, mask[b].sum()), 0.003), np.ones((1, mask[b].sum()), bool),
                                            np.tile(DOWN, (1, mask[b].sum(), 1))))
        np.testing.assert_allclose(sol.x[b], one.x[0], atol=1e-9)
        np.testing.assert_allclose(sol.cov[b], one.cov[0], rtol=1e-9)


def test_B4_tip():
    A = np.array([1000.0, 2000.0, 1500.0]) / 1000
    B = A + 0.450 * np.array([0.6, 0.0, -0.8])
    V, _ = probe_tip(A, B, np.eye(6) * 1e-6, 0.540, 0.450, 1e-5, 1e-5)
    np.testing.assert_allclose(V, [1.324, 2.000, 1.068], atol=1e-9)
    assert np.linalg.norm(V - B) == pytest.approx(0.090)


def test_T_TIP_1_book_example():
    """book §8.7.3 eqs. 8.91–8.97, J at the measured ‖B − A‖ (E22), ∂/∂d(A−B) negative (E20)."""
    A = np.array([1.500, 1.300, 2.000])
    B = np.array([1.700, 0.896, 2.000])
    SA = 1e-6 * np.array([[15, -1, -12], [-1, 35, -30], [-12, -30, 35]])
    SB = 1e-6 * np.array([[20, -5, -20], [-5, 20, -15], [-20, -15, 25]])
    d_AB = float(np.linalg.norm(B - A))
    assert d_AB == pytest.approx(0.450795, abs=1e-6)
    J = tip_jacobian(A, B, 0.540, d_AB)
    assert J[0, 0] == pytest.approx(-0.1979, abs=1e-4) and J[0, 3] == pytest.approx(1.1979, abs=1e-4)
    assert J[0, 6] == pytest.approx(0.4437, abs=1e-4) and J[1, 6] == pytest.approx(-0.8962, abs=1e-4)
    assert J[0, 7] == pytest.approx(-0.5315, abs=1e-4) and J[1, 7] == pytest.approx(1.0735, abs=1e-4)
    cov_AB = np.zeros((6, 6))
    cov_AB[:3, :3], cov_AB[3:, 3:] = SA, SB
    _, SV = probe_tip(A, B, cov_AB, 0.540, d_AB, 1e-5, 1e-5)
    book = [[0.0000292859, -0.0000072138, -0.0000291684], [-0.0000072138, 0.0000300693, -0.0000226986],
            [-0.0000291684, -0.0000226986, 0.0000372437]]
    np.testing.assert_allclose(SV, book, atol=2e-10)
    U = 2 * np.sqrt(np.diag(SV))
    np.testing.assert_allclose(U, [0.011, 0.011, 0.012], atol=5e-4)
    V2, SV2 = probe_tip_independent(A, B, SA, SB, 0.540, d_AB, 1e-5, 1e-5)  # the tracker's closed form
    np.testing.assert_allclose(SV2, book, atol=2e-10)
    np.testing.assert_allclose(V2, probe_tip(A, B, cov_AB, 0.540, d_AB, 1e-5, 1e-5)[0], rtol=1e-15)

    assert 2 * np.sqrt(np.trace(SV)) == pytest.approx(0.019657, abs=5e-6)
    # E21: the book's Σ_A and Σ_B are not positive semi-definite; the wire validator refuses them.
    from lvmd.errors import WireError
    from lvmd.model import check_covariance
    for bad in (SA, SB, SV):
        with pytest.raises(WireError):
            check_covariance(bad)


def test_closed_form_tip_is_the_jacobian_product():
    """probe_tip_independent equals J Σ_E Jᵀ (book eq. 8.86) with block-diagonal Σ_E (eq. 8.88)."""
    rng = np.random.default_rng(8)
    for _ in range(100):
        A = rng.normal(size=3)
        B = A + rng.normal(size=3) * 0.3
        a, b = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
        cA, cB = a @ a.T * 1e-6, b @ b.T * 1e-6
        d_AV, d_AB, s1, s2 = rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.5), rng.uniform(0, 1e-4), rng.uniform(0, 1e-4)
        V, S = probe_tip(A, B, joint_cov(cA, cB), d_AV, d_AB, s1, s2)
        V2, S2 = probe_tip_independent(A, B, cA, cB, d_AV, d_AB, s1, s2)
        np.testing.assert_allclose(V2, V, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(S2, S, rtol=1e-9, atol=1e-18)

def test_T_D4_1_probe_length_limits():
    """book §6.4.2: σ̂_AB = 17.3 mm, α = 0.05 two-sided → ±33.9 mm (book rounds to 34.0)."""
    A = np.zeros(3)
    for eps, passed in ((0.038, False), (0.030, True), (-0.038, False)):
        c = probe_length_check(A, np.array([0.450 + eps, 0, 0]), 0.450, 0.0173, 0.05)
        assert c.threshold == pytest.approx(0.0339, abs=1.5e-4)
        assert c.passed is passed
        assert c.statistic == pytest.approx(eps)


def test_T_D3_1_energy_threshold_book_dof():
    """book §6.5.2 eq. 6.23: σ̂² = 100 mm², N = 5, α = 0.05, ν = N − 1 → χ² limit 9.4877."""
    c = energy_check(5.0, 5, 0.05, dof_mode="book")
    assert c.dof == 4 and c.threshold == pytest.approx(9.4877, abs=1e-4)
    ef_limit = c.threshold * 100.0 / 5
    assert ef_limit == pytest.approx(189.75, abs=0.01)
    assert energy_check(5.0, 5, 0.05).dof == 2  # redundancy mode (E2)


def test_T_EST_1_zero_mean_rms():
    assert sigma_hat_zero_mean([3.0, -4.0]) == pytest.approx(np.sqrt(12.5))
    assert sigma_hat_zero_mean([1.0, 1.0, 1.0, 1.0]) == pytest.approx(1.0)  # mean is not removed


def test_T_LS_2_weighted_step_and_full_covariance():
    """book §8.7.2, Table 8.3: N and T reproduce with P = (10 Σ_d)⁻¹ and Δd = d − G⁰ (E17, E19);
    Σ̂_P of eq. 8.85 with Σ_d, Σ_C as printed and Σ_B = 5.11e−8 I (E18, the missing eq. 8.77)."""
    from lvmd.uncertainty.mlpu import adjustment_covariance, beacon_jacobian
    Sd = 1e-7 * np.diag([16, 13, 24, 20, 18, 25])
    SC = 1e-7 * np.diag([16, 18, 13, 15, 18, 11])
    P = np.linalg.inv(10 * Sd)
    r = gauss_newton_step(T82_XYZ, T82_D, P, np.zeros(3))
    np.testing.assert_allclose(r["N"], [[111733.29583, 88095.63587, 113249.52959],
                                        [88095.63587, 84823.62483, 101797.90745],
                                        [113249.52959, 101797.90745, 130088.37849]], rtol=1e-9)
    np.testing.assert_allclose(r["T"], [154188.3339, 135275.7790, 169894.6794], rtol=1e-8)
    np.testing.assert_allclose(r["x"], [0.4983, 0.5016, 0.4797], atol=5e-5)
    A = r["A"]
    cov = adjustment_covariance(A, np.linalg.inv(Sd), Sd, beacon_jacobian(T82_XYZ, np.zeros(3)),
                                5.11e-8 * np.eye(18), -np.eye(6), SC)
    book = np.array([[1.478e-5, -3.7e-7, -1.303e-5], [-3.7e-7, 3.844e-5, -2.950e-5], [-1.303e-5, -2.950e-5, 3.615e-5]])
    np.testing.assert_allclose(np.diag(cov), np.diag(book), rtol=0.01)
    off = ~np.eye(3, dtype=bool)
    np.testing.assert_allclose(cov[off], book[off], atol=2e-7)
    # with P = Σ_d⁻¹ and no other inputs the sandwich is N⁻¹ (book eq. 8.74's first term)
    np.testing.assert_allclose(adjustment_covariance(A, np.linalg.inv(Sd), Sd),
                               np.linalg.inv(A.T @ np.linalg.inv(Sd) @ A), rtol=1e-9)


def test_B5_tdoa_distance():
    """book eqs. 3.7 vs 3.8: Δt = 10 ms, s = 340 m/s → 3.4000039 m vs 3.4 m."""
    from drivers.cricket import tdoa_distance
    assert tdoa_distance(0.010, 340.0) == pytest.approx(3.4000039, abs=1e-7)
    assert 340.0 * 0.010 == pytest.approx(3.4)


def test_T_D2_1_transmitter_receiver_check():
    """book §6.6.2 eqs. 6.33–6.35: σ̂_TR = 12.9 mm, α = 0.05 → ±25.28 mm; link 1 (31.4 mm) fails."""
    from lvmd.diagnostics.checks import sidak_alpha, transmitter_receiver_check
    d_R = [2104.8, 1713.4, 1831.4, 2355.6, 2215.2]
    d_T = [2136.2, 1695.5, 1818.7, 2357.7, 2221.9]
    c = transmitter_receiver_check(d_T, d_R, 12.9, 0.05)
    assert c.threshold == pytest.approx(25.28, abs=0.01) and not c.passed and c.offending == ["1"]
    assert c.statistic == pytest.approx(31.4, abs=1e-9)
    # Šidák: the five links together at 5 % → α_link = 1.02 %, limit ±33.2 mm: link 1 then passes
    s = transmitter_receiver_check(d_T, d_R, 12.9, 0.05, sidak=True)
    assert s.alpha == pytest.approx(sidak_alpha(0.05, 5)) and s.threshold == pytest.approx(33.2, abs=0.1)
    assert s.passed


def test_T_D3_2_and_3_energy_from_residuals():
    """book eqs. 6.24–6.27: residuals of d_M − d_C give EF ≈ 902.5 mm² → χ²* = 45.12 → reject; after
    correcting d_M1 to 2004.8 mm the book re-solves (beacons only in its Fig. 6.8) and reports
    EF ≅ 41 mm² → χ²* = 2.05 → accept (σ̂² = 100 mm², ν = N − 1)."""
    from lvmd.diagnostics.checks import energy_from_residuals
    d_M = np.array([2104.8, 1713.4, 1831.4, 2355.6, 2215.2])
    d_C = np.array([2060.7, 1716.5, 1865.9, 2381.9, 2189.2])
    ef, c = energy_from_residuals(d_M - d_C, 10.0, 0.05)
    assert ef == pytest.approx(902.5, abs=2.0) and c.statistic == pytest.approx(45.12, abs=0.1) and not c.passed
    from lvmd.diagnostics.checks import energy_check
    c2 = energy_check(5 * 41.0 / 100.0, 5, 0.05, dof_mode="book")
    assert c2.statistic == pytest.approx(2.05) and c2.passed
