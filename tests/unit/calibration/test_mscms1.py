"""The MScMS-I procedures (book §5.5; issue 12): exact recovery from noise-free distances, the
necessary conditions (§5.5.1–5.5.3; digest 4(d) 5), the MDS start, the mirror choice, and on the
book's own test (§5.5.4, sessions through the Cricket driver) the ordering of the procedures
ε(1) < ε(3) < ε(2) for each of the four topologies, and procedures 1 and 3 degrading with what
they assume (a known artefact pose, a flat support)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from lvmd.calibration.evaluation import epsilon, weighted_rigid_fit
from lvmd.calibration.layout import Rows, adjust, multilaterate
from lvmd.calibration.mds import embed, orthogonal_fit
from lvmd.calibration.mscms1 import Mscms1
from lvmd.calibration.plan import parse_plan
from lvmd.calibration.stations import CalibrationError
from lvmd.geometry import rotation
from lvmd.model import Observation
from lvmd.site import parse_site
from sims.mscms1_book import ARTEFACT, TOPOLOGIES, placements, topology
from tests.support.mscms1_sessions import session

T0 = 1_800_000_000_000_000_000
SIGMA = 1e-3


def _exact(n=12, seed=3, drop=(), perturb=0.05, method="mscms1-free", datum="free", sigma=SIGMA, relief=0.0):
    """Noise-free distances of n ceiling nodes to the artefact's devices at the 7 placements; a
    (node, station, device) in `drop` is not heard; `relief`: the nodes' heights spread by ± that."""
    beacons = topology(n, seed)
    for k, b in enumerate(beacons):
        b.position = b.position + [0.0, 0.0, relief * np.sin(2.0 * k)]
    poses = placements(seed)
    rng = np.random.default_rng(seed)
    site = parse_site(
        {
            "site": {"name": "exact"},
            "sensor": [
                {
                    "id": b.sensor_id,
                    "kind": "distance",
                    "position": [float(v) for v in b.position + rng.uniform(-perturb, perturb, 3)],
                    "rotation": list(b.rotation),
                    "sigma": {"d": sigma},
                }
                for b in beacons
            ],
        }
    )
    plan = parse_plan(
        {
            "calibration": {
                "method": method,
                "datum": datum,
                "estimate": ["us-*"],
                "body": [{"id": "artefact", "targets": {k: list(v) for k, v in ARTEFACT.items()}}],
                "station": [
                    {
                        "id": f"s{k + 1}",
                        "body": "artefact",
                        "t_start_ns": T0 + 10**10 * k,
                        "t_end_ns": T0 + 10**10 * k + 10**9,
                        "pose": [float(v) for v in p],
                    }
                    for k, p in enumerate(poses)
                ],
            }
        }
    )
    obs = []
    for k, p in enumerate(poses):
        R = rotation(*p[3:])
        for lab, q in ARTEFACT.items():
            X = R @ np.array(q) + p[:3]
            for b in beacons:
                d = float(np.linalg.norm(X - b.position))
                # about the cone of sims.cricket at this height: within ≈ 3 m horizontally
                if d < 4.3 and (b.sensor_id, f"s{k + 1}", lab) not in drop:
                    obs.append(
                        Observation(
                            "exact",
                            b.sensor_id,
                            lab,
                            T0 + 10**10 * k + 5 * 10**8,
                            0,
                            "distance",
                            {"d": d},
                            np.array([[sigma**2]]),
                            {},
                        )
                    )
    return site, plan, obs, {b.sensor_id: b.position for b in beacons}


def _layout_error(res, truth, planar=False):
    ids = sorted(res.positions)
    X, Y = np.array([res.positions[i] for i in ids]), np.array([truth[i] for i in ids])
    return epsilon(X, Y)


@pytest.mark.parametrize("method", ["mscms1-anchored", "mscms1-free", "mscms1-planar"])
def test_noise_free_distances_give_the_layout_exactly(method):
    """(Procedure 2 on nodes at different heights: on one plane, inter-node distances do not see
    the nodes' offsets from it to first order — test_a_flat_ceiling_leaves_procedure_2_blind_across_it.)"""
    site, plan, obs, truth = _exact(
        method=method,
        datum="fixed" if method == "mscms1-anchored" else "free",
        relief=0.3 if method == "mscms1-free" else 0.0,
    )
    res = Mscms1(site, plan, obs).solve()
    assert res.converged and not res.rejected and len(res.positions) == 12
    assert _layout_error(res, truth) < 1e-6
    if method == "mscms1-anchored":  # the stations' frame itself: no fit needed
        assert max(np.linalg.norm(res.positions[s] - truth[s]) for s in truth) < 1e-6


def test_a_flat_ceiling_leaves_procedure_2_blind_across_it():
    """Coplanar nodes: a node's move off the plane changes its distances to the others only to
    second order, so procedure 2's covariance says σ_z ≫ σ_xy (and procedure 3, which takes z
    from the artefact frames, does not have the blind direction)."""
    site, plan, obs, _ = _exact()
    free = Mscms1(site, plan, obs).solve()
    planar = Mscms1(site, replace(plan, method="mscms1-planar"), obs).solve()
    for sid, Q in free.cov.items():
        assert Q[2, 2] > 100 * max(Q[0, 0], Q[1, 1]), sid
        assert planar.cov[sid][2, 2] < 10 * max(planar.cov[sid][0, 0], planar.cov[sid][1, 1]), sid


def test_the_anchor_free_layout_keeps_the_drawing_frame_and_held_nodes_fix_it():
    site, plan, obs, truth = _exact(method="mscms1-free", datum="fixed", relief=0.3)
    held = ["us-01", "us-02", "us-03"]
    plan = replace(plan, estimate=[s for s in truth if s not in held])
    doc = site.document
    for t in doc["sensor"]:
        if t["id"] in held:
            t["position"] = [float(v) for v in truth[t["id"]]]
    m = Mscms1(parse_site(doc), plan, obs)
    assert m.held == held
    res = m.solve()
    assert max(np.linalg.norm(res.positions[s] - truth[s]) for s in res.positions) < 1e-6


def test_procedure_1_refuses_a_node_with_three_reference_distances():
    site, plan, obs, _ = _exact(method="mscms1-anchored", datum="fixed")
    heard = sorted({(o.t_ns, o.target) for o in obs if o.sensor == "us-05"})
    keep = set(heard[:3])
    obs = [o for o in obs if o.sensor != "us-05" or (o.t_ns, o.target) in keep]
    res = Mscms1(site, plan, obs).solve()
    assert "us-05" in res.rejected and "eq. 5.3" in res.rejected["us-05"] and "us-05" not in res.positions
    assert res.connections["us-05"] == 3 and len(res.positions) == 11


@pytest.mark.parametrize("method, need", [("mscms1-free", 4), ("mscms1-planar", 3)])
def test_the_anchor_free_procedures_flag_a_node_with_too_few_neighbours(method, need):
    """A node heard at one station only, where `need` − 1 other nodes are localised with it."""
    site, plan, obs, truth = _exact(method=method)
    k_keep = "s4"
    others = {}
    for o in obs:
        st = plan.station_at(o.t_ns).id
        if st == k_keep and o.sensor != "us-07":
            others.setdefault(o.sensor, set()).add(o.target)
    localised = sorted(s for s, t in others.items() if len(t) >= 3)
    keep_nodes = set(localised[: need - 1])
    st4 = plan.station(k_keep)
    pruned = [o for o in obs if o.sensor != "us-07" or st4.t_start_ns <= o.t_ns <= st4.t_end_ns]
    # at s4, only need − 1 other nodes are heard (the rest of s4 dropped)
    pruned = [o for o in pruned if not (st4.t_start_ns <= o.t_ns <= st4.t_end_ns) or o.sensor in keep_nodes | {"us-07"}]
    res = Mscms1(site, plan, pruned).solve()
    assert "us-07" in res.rejected and f"needs ≥ {need}" in res.rejected["us-07"]


def test_a_node_is_localised_in_an_artefact_frame_only_from_three_devices():
    site, plan, obs, _ = _exact()
    m = Mscms1(site, plan, [o for o in obs if o.sensor != "us-02" or o.target in ("R0", "R1")])
    assert not any(node == "us-02" for node, _ in m.local_positions())
    res = m.solve()
    assert "us-02" in res.rejected


def test_methods_refuse_what_they_cannot_do():
    site, plan, obs, _ = _exact(method="mscms1-anchored", datum="fixed")
    with pytest.raises(CalibrationError, match="needs every station's `pose`"):
        stations = [replace(s, pose=None) if s.id == "s2" else s for s in plan.stations]
        Mscms1(site, replace(plan, stations=stations), obs)
    with pytest.raises(CalibrationError, match="datum = 'fixed'"):
        Mscms1(site, replace(plan, datum="free"), obs)
    with pytest.raises(CalibrationError, match="only 0 of them"):
        Mscms1(site, replace(plan, method="mscms1-free", datum="fixed"), obs).solve()


def test_mds_is_exact_on_complete_distances_and_starts_the_adjustment_on_incomplete_ones():
    rng = np.random.default_rng(4)
    X = np.column_stack([rng.uniform(0, 6, 15), rng.uniform(0, 5, 15), rng.uniform(-0.5, 0.5, 15)])
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    Y = embed(D, np.ones_like(D, bool), 3)
    Q, t = orthogonal_fit(Y, X)
    assert np.max(np.abs(Y @ Q.T + t - X)) < 1e-6
    known = D < 3.5  # about half the pairs
    Y = embed(D, known, 3)
    i, j = np.nonzero(np.triu(known, 1))
    sol = adjust(Y, Rows(i, j, D[i, j], np.full(len(i), 1e-3)), free=True)
    Z = sol.x.reshape(-1, 3)
    Q, t = orthogonal_fit(Z, X)
    assert sol.converged and np.max(np.abs(Z @ Q.T + t - X)) < 1e-6
    with pytest.raises(CalibrationError, match="separate groups"):
        far = np.vstack([X, X + [30, 0, 0]])
        Df = np.linalg.norm(far[:, None] - far[None], axis=2)
        embed(Df, Df < 3.5, 3)


def test_multilateration_from_coplanar_references_takes_the_side_the_node_faces():
    refs = np.array([[0.0, 0, 0], [0.7, 0, 0], [0.7, 0.7, 0], [0, 0.7, 0], [0.35, 0.35, 0]])
    for C in (np.array([1.0, 2.0, 2.8]), np.array([-1.0, 0.5, -2.0])):
        d = np.linalg.norm(refs - C, axis=1)
        assert np.allclose(multilaterate(refs, d, np.sign(C[2]) * np.array([0, 0, 1.0])), C, atol=1e-9)
        assert multilaterate(refs, d, -np.sign(C[2]) * np.array([0, 0, 1.0]))[2] == pytest.approx(-C[2])


def test_epsilon_is_invariant_to_a_rigid_motion_and_the_robust_fit_shrugs_off_one_bad_node():
    rng = np.random.default_rng(5)
    Y = rng.uniform(0, 5, (16, 3))
    X = Y + rng.normal(0, 0.005, Y.shape)
    R = rotation(0.3, -0.2, 1.1)
    assert epsilon(X @ R.T + [4, -2, 1], Y) == pytest.approx(epsilon(X, Y), abs=1e-12)
    bad = X.copy()
    bad[0] += [0.5, 0, 0]
    Rr, tr, w = __import__("lvmd.calibration.evaluation", fromlist=["robust_rigid_fit"]).robust_rigid_fit(bad, Y)
    Rl, tl = weighted_rigid_fit(bad, Y, np.ones(16))
    good = slice(1, None)
    moved_robust = np.sqrt(np.mean(np.sum((Y[good] - (bad[good] @ Rr.T + tr)) ** 2, 1)))
    moved_ls = np.sqrt(np.mean(np.sum((Y[good] - (bad[good] @ Rl.T + tl)) ** 2, 1)))
    clean = np.sqrt(np.mean(np.sum((Y[good] - X[good]) ** 2, 1)))
    assert w[0] < 0.2 and moved_robust < 1.2 * clean < moved_ls


def _eps(s, method):
    plan = replace(s.plan, method=method, datum="fixed" if method == "mscms1-anchored" else "free")
    res = Mscms1(s.site, plan, s.observations).solve()
    assert not res.rejected, res.rejected
    return _layout_error(res, s.truth)


@pytest.mark.slow
def test_the_book_ordering_of_the_procedures_holds_for_each_topology():
    """§5.5.4 / Fig. 5.11: procedure 1 best, 2 worst, 3 close to 1 — of the means over 5
    replications (the same data fed to all three), for each of the four topologies."""
    table = {}
    for n in TOPOLOGIES:
        eps = {m: [] for m in ("mscms1-anchored", "mscms1-planar", "mscms1-free")}
        for rep in range(5):
            s = session(n, seed=100 * n + rep)
            for m in eps:
                eps[m].append(_eps(s, m))
        table[n] = {m: float(np.mean(v)) for m, v in eps.items()}
    for n, e in table.items():
        assert e["mscms1-anchored"] < e["mscms1-planar"] < e["mscms1-free"], (n, table)


@pytest.mark.slow
def test_procedure_1_degrades_with_the_artefact_pose_error_and_procedure_3_with_a_rough_support():
    seeds = range(3)
    p1 = [
        np.mean([_eps(session(16, seed=s, pose_error_m=err), "mscms1-anchored") for s in seeds]) for err in (0.0, 0.02)
    ]
    p3 = [np.mean([_eps(session(16, seed=s, planar=flat), "mscms1-planar") for s in seeds]) for flat in (True, False)]
    assert p1[1] > 2 * p1[0] and p3[1] > 2 * p3[0], (p1, p3)


def test_procedure_1_covariance_is_honest_over_replications():
    """The anchored positions against the truth, NEES summed over 6 sessions of 8 nodes (clean:
    the late-cycle errors are a bias the σ does not state): inside χ²(3N) at 99.9 %."""
    total, dof = 0.0, 0
    for seed in range(6):
        s = session(8, seed=seed, clean=True)
        res = Mscms1(s.site, replace(s.plan, method="mscms1-anchored", datum="fixed"), s.observations).solve()
        for sid, X in res.positions.items():
            e = X - s.truth[sid]
            total += float(e @ np.linalg.solve(res.cov[sid], e))
            dof += 3
    assert chi2.ppf(0.0005, dof) < total < chi2.ppf(0.9995, dof), (total, dof)


def test_the_median_factor_matches_the_spread_of_simulated_medians():
    """σ(median)·√n/σ by quadrature against 10⁵ medians per n (fixed seed; the spread's own
    relative standard error is 1/√(2·10⁵) ≈ 0.22 %, so 1 % is ≈ 4.5 of them)."""
    from lvmd.calibration.mscms1 import median_factor

    rng = np.random.default_rng(8)
    for n in (1, 2, 3, 4, 5, 10, 30):
        spread = float(np.median(rng.normal(size=(100_000, n)), axis=1).std() * np.sqrt(n))
        assert median_factor(n) == pytest.approx(spread, rel=0.01), n


def test_the_timing_plan_is_table_5_1s():
    """Book Table 5.1: 7 placements of 30 s; 7 min of acquisition for procedures 2 and 3 (30 s
    handling), 14 min for procedure 1 (1.5 min: careful positioning); set-up 1 min against 2 h."""
    from lvmd.calibration.evaluation import timing_plan

    for method, minutes, setup_min in (("mscms1-anchored", 14, 120), ("mscms1-free", 7, 1), ("mscms1-planar", 7, 1)):
        plan = timing_plan(method)
        assert plan.acquisition_s / 60 == pytest.approx(minutes) and plan.setup_s / 60 == pytest.approx(setup_min)


@pytest.mark.slow
def test_network_solves_the_books_anchor_free_sessions_honestly():
    """Seed 003's `network` on book §5.5.4's data, nothing held (datum free, the stations' poses
    unknown): the resection start (lvmd.calibration.starts) leads it to the truth. The layout's
    error after the rigid fit the free datum leaves open, against the joint covariance (its
    pseudo-inverse: the 6 gauge directions carry none), is χ²(3N − 6) — summed over 3 clean
    16-node sessions, inside the 99.9 % band."""
    from lvmd.calibration.network import Network

    total, dof = 0.0, 0
    for seed in range(3):
        s = session(16, seed=seed, clean=True)
        plan = replace(s.plan, method="network", datum="free", stations=[replace(st, pose=None) for st in s.plan.stations])
        net = Network(s.site, plan, s.observations)
        sol = net.solve()
        assert sol.converged and 0.8 < sol.s0 < 1.2
        ids = list(net.layout.sensor_col)
        cols = np.concatenate([net.layout.sensor_col[i] + np.arange(3) for i in ids])
        X = sol.x[cols].reshape(-1, 3)
        Y = np.array([s.truth[i] for i in ids])
        R, t = weighted_rigid_fit(X, Y, np.ones(len(ids)))
        e = ((Y - (X @ R.T + t)) @ R).ravel()            # back in the solution's axes
        total += float(e @ np.linalg.pinv(sol.Q[np.ix_(cols, cols)], rcond=1e-10) @ e)
        dof += 3 * len(ids) - 6
    assert chi2.ppf(0.0005, dof) < total < chi2.ppf(0.9995, dof), (total, dof)
