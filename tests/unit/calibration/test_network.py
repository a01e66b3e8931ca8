"""Calibration, method `network` (seed 003; issue 12): the rows against central differences of
the measurement functions, noise-free recovery from installation-drawing poses, the datum, and a
Monte Carlo whose NEES and σ̂0 follow their χ² laws (seed 003 §6.5 tests 2–5)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lvmd.calibration.network import Network
from lvmd.calibration.stations import CalibrationError
from lvmd.calibration.plan import parse_plan
from lvmd.errors import SiteError
from lvmd.fusion.equations import observation_rows
from lvmd.fusion.rigid import body_rows, rotations
from lvmd.geometry import angles_of, rotation
from lvmd.site import parse_site
from sims import calsession as calsim


def _num_jac(f, x, h=1e-6):
    cols = []
    for k in range(len(x)):
        e = np.zeros(len(x))
        e[k] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, -1)


@pytest.mark.parametrize("kind", ["distance", "angles", "hybrid"])
def test_the_rows_jacobians_are_the_derivatives_of_the_prediction(kind):
    """Every block of body_rows against central differences of the residual itself."""
    rng = np.random.default_rng(3)
    m = {"distance": 1, "angles": 2, "hybrid": 3}[kind]
    for _ in range(20):
        X0, sa = rng.uniform(-3, 3, 3), rng.uniform(-1, 1, 3)
        Xp, pa, p = rng.uniform(-1, 1, 3) + [4, 0, 0], rng.uniform(-1, 1, 3), rng.uniform(-0.3, 0.3, 3)
        val = np.array([3.0, 0.2, 0.1])[-m:] if kind != "hybrid" else np.array([3.0, 0.2, 0.1])
        val = val if kind != "distance" else np.array([3.0])
        cov = np.eye(m) * 1e-6

        def r(X0=X0, sa=sa, Xp=Xp, pa=pa, p=p):
            return body_rows(kind, val[None], cov[None], X0[None], sa[None], Xp[None], pa[None], p[None]).r[0]

        rows = body_rows(kind, val[None], cov[None], X0[None], sa[None], Xp[None], pa[None], p[None])
        # r = observed − predicted: its derivative is minus the prediction's
        for name, got, f, x in (
            ("sensor position", rows.d_sensor_pos, lambda v: r(X0=v), X0),
            ("sensor angles", rows.d_sensor_ang, lambda v: r(sa=v), sa),
            ("station position", rows.d_station_pos, lambda v: r(Xp=v), Xp),
            ("station angles", rows.d_station_ang, lambda v: r(pa=v), pa),
            ("target", rows.d_target, lambda v: r(p=v), p),
        ):
            np.testing.assert_allclose(got[0], -_num_jac(f, x), rtol=1e-5, atol=1e-8, err_msg=name)


def test_angles_of_inverts_the_rotation_and_rotations_is_batched():
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-1.5, 1.5), rng.uniform(-np.pi, np.pi)])
        np.testing.assert_allclose(angles_of(rotation(*a)), a, atol=1e-12)
    A = rng.uniform(-1, 1, (4, 3))
    np.testing.assert_allclose(rotations(A)[2], rotation(*A[2]))


def _session(rng, perturb=(0.05, np.radians(2)), noise=True, datum="fixed", held=("lt-1",), sensors=None,
             n_stations=12, samples=3):
    sensors = sensors or calsim.network(rng)
    poses = calsim.stations(rng, n_stations)
    obs = calsim.observe(rng, sensors, poses, samples=samples, noise=noise)
    site = parse_site(calsim.site_document(sensors, rng, *perturb, held=held), "cal.toml")
    est = [s["id"] for s in sensors if s["id"] not in held]
    plan = parse_plan(calsim.plan_document(est, datum=datum, n_stations=n_stations), "plan.toml")
    return sensors, poses, Network(site, plan, obs)


def test_noise_free_observations_give_the_truth_back_from_drawing_poses():
    """±50 mm, ±2° starts (the issue's default installation-drawing error): the truth to 1e-9."""
    rng = np.random.default_rng(4)
    sensors, poses, net = _session(rng, noise=False)
    sol = net.solve()
    assert sol.converged and sol.chi2 < 1e-12
    sens, st, _ = net.unpack(sol.x)
    for s in sensors:
        p, a = sens[s["id"]]
        assert np.linalg.norm(p - s["position"]) < 1e-9, s["id"]
        if s["kind"] != "distance":
            R = rotation(*a)
            assert np.abs(R - rotation(*s["angles"])).max() < 1e-9, s["id"]
    for k, (Xp, _) in enumerate(poses):
        assert np.linalg.norm(st[f"s{k + 1}"][0] - Xp) < 1e-9


def test_a_free_datum_solves_a_network_with_nothing_held_up_to_its_frame():
    """datum = 'free' with every sensor estimated (the contract: also distance-only): the shape is
    the truth's, the frame the inner constraints choose (its distances between sensors are exact)."""
    rng = np.random.default_rng(6)
    sensors = [s for s in calsim.network(rng, n_hybrid=0, n_angles=0, n_distance=8)]
    for s in sensors:
        s["position"][2] = rng.uniform(2.2, 3.2)   # not coplanar: no mirror twin
    sensors, _, net = _session(rng, noise=False, datum="free", held=(), sensors=sensors, samples=1)
    sol = net.solve()
    assert sol.converged and sol.chi2 < 1e-12 and sol.datum_defect == 6
    sens, _, _ = net.unpack(sol.x)
    P = np.array([sens[s["id"]][0] for s in sensors])
    T = np.array([s["position"] for s in sensors])
    D = np.linalg.norm(P[:, None] - P[None], axis=-1) - np.linalg.norm(T[:, None] - T[None], axis=-1)
    assert np.abs(D).max() < 1e-8
    assert np.linalg.matrix_rank(sol.Q[:24, :24], tol=1e-12 * np.abs(sol.Q).max()) == 24 - 6


def test_a_fixed_datum_with_nothing_held_is_refused():
    rng = np.random.default_rng(2)
    with pytest.raises(CalibrationError, match="needs a held sensor"):
        _session(rng, held=())


@pytest.mark.slow  # a Monte Carlo honesty check: the fast layer leaves it to the whole suite
def test_the_calibration_is_honest_nees_and_s0_follow_their_chi2_laws():
    """200 noisy sessions of one layout (seed 003 §6.5 test 4): each estimated sensor's pose error
    against its own covariance is χ²(6) (cameras) or χ²(3) (beacons); σ̂0² ~ χ²(dof)/dof.
    Bands: the mean of 200 χ²(k) is k ± 3√(2k/200)."""
    rng = np.random.default_rng(1507)
    sensors = calsim.network(rng, n_hybrid=1, n_angles=3, n_distance=3)
    poses = calsim.stations(rng, 8)
    site = parse_site(calsim.site_document(sensors, rng, 0.05, np.radians(2), held=["lt-1"]), "cal.toml")
    est = [s["id"] for s in sensors if s["id"] != "lt-1"]
    plan = parse_plan(calsim.plan_document(est, n_stations=8), "plan.toml")
    runs = 200
    nees: dict[str, list[float]] = {s: [] for s in est}
    s0sq = []
    for _ in range(runs):
        net = Network(site, plan, calsim.observe(rng, sensors, poses, samples=1))
        sol = net.solve()
        assert sol.converged
        s0sq.append(sol.s0**2)
        for s in sensors:
            if s["id"] == "lt-1":
                continue
            c = net.layout.sensor_col[s["id"]]
            k = 3 if s["kind"] == "distance" else 6
            truth = np.concatenate([s["position"], s["angles"]])[:k]
            e = sol.x[c : c + k] - truth
            e[3:] = (e[3:] + np.pi) % (2 * np.pi) - np.pi
            nees[s["id"]].append(float(e @ np.linalg.solve(sol.Q[c : c + k, c : c + k], e)))
    for sid, v in nees.items():
        k = 3 if sid.startswith("us") else 6
        band = 3 * np.sqrt(2 * k / runs)
        assert abs(np.mean(v) - k) < band, (sid, np.mean(v))
        # the 95 % quantile of χ²(k): about 95 % of runs below it (binomial 3σ: ± 4.6 %)
        assert abs(np.mean(np.array(v) <= chi2.ppf(0.95, k)) - 0.95) < 0.046, sid
    dof = sol.dof
    assert abs(np.mean(s0sq) - 1) < 3 * np.sqrt(2 / dof / runs)


def test_a_plan_names_the_key_it_cannot_use():
    good = calsim.plan_document(["cam-*"])
    parse_plan(good, "p.toml")
    bad = calsim.plan_document(["cam-*"])
    bad["calibration"]["station"][1]["t_start_ns"] = bad["calibration"]["station"][0]["t_end_ns"]
    with pytest.raises(SiteError, match=r"p.toml: calibration.station: stations 's1' and 's2' overlap"):
        parse_plan(bad, "p.toml")
    bad = calsim.plan_document(["cam-*"])
    bad["calibration"]["method"] = "magic"
    with pytest.raises(SiteError, match=r"calibration.method: expected one of network"):
        parse_plan(bad, "p.toml")
    bad = calsim.plan_document(["cam-*"])
    bad["calibration"]["station"][0]["body"] = "bar"
    with pytest.raises(SiteError, match=r"calibration.station\[0\].body: no body 'bar'"):
        parse_plan(bad, "p.toml")
    assert parse_plan(good, "p.toml").robust  # data snooping unless the plan says robust = false
    flagged_only = calsim.plan_document(["cam-*"])
    flagged_only["calibration"]["robust"] = False
    assert not parse_plan(flagged_only, "p.toml").robust
    flagged_only["calibration"]["robust"] = "yes"
    with pytest.raises(SiteError, match=r"robust"):
        parse_plan(flagged_only, "p.toml")


def test_observation_rows_batched_equal_one_at_a_time():
    rng = np.random.default_rng(9)
    val = rng.uniform(-1, 1, (5, 2))
    cov = np.array([np.eye(2) * 1e-6] * 5)
    X0, R, X = rng.uniform(-1, 1, (5, 3)), rotations(rng.uniform(-1, 1, (5, 3))), rng.uniform(2, 3, (5, 3))
    batch = observation_rows("angles", val, cov, X0, R, X)
    for i in range(5):
        one = observation_rows("angles", val[i], cov[i], X0[i], R[i], X[i])
        for b, o in zip(batch, one, strict=True):
            np.testing.assert_allclose(b[i], o)


def test_blunders_are_found_and_do_not_pull_the_poses():
    """5 % of the observations with a 10σ blunder on one component (issue 12): the robust solve
    (iterated data snooping) flags ≥ 95 % of them and ≤ 1 % of the others, and the poses stay within
    1.2 × the clean run's error."""
    rng = np.random.default_rng(77)
    sensors = calsim.network(rng)
    poses = calsim.stations(rng, 12)
    site = parse_site(calsim.site_document(sensors, rng, 0.05, np.radians(2), held=["lt-1"]), "cal.toml")
    est = [s["id"] for s in sensors if s["id"] != "lt-1"]
    plan = parse_plan(calsim.plan_document(est, n_stations=12), "plan.toml")
    clean = calsim.observe(rng, sensors, poses, samples=2)
    bad = set(rng.choice(len(clean), size=len(clean) // 20, replace=False).tolist())
    dirty = []
    for i, o in enumerate(clean):
        if i in bad:
            c = rng.integers(len(o.components))
            name = o.components[c]
            vals = dict(o.values)
            vals[name] += rng.choice([-1, 1]) * 10 * np.sqrt(o.cov[c, c])
            o = type(o)(o.site, o.sensor, o.target, o.t_ns, o.seq, o.kind, vals, o.cov, {})
        dirty.append(o)

    def worst(net, sol):
        sens, _, _ = net.unpack(sol.x)
        return max(np.linalg.norm(sens[s["id"]][0] - s["position"]) for s in sensors)

    ref_net = Network(site, plan, clean)
    ref = worst(ref_net, ref_net.solve())
    net = Network(site, plan, dirty)
    sol = net.solve(robust=True)
    assert sol.converged
    # which observation each row belongs to, in the network's order
    order = [o for kind in net.groups for o, _ in net.assigned.obs if o.kind == kind]
    index = {id(o): i for i, o in enumerate(dirty)}
    flagged = set()
    for k, rows in enumerate(net._observation_rows()):
        if np.any(np.abs(sol.w[rows]) > 3.29):
            flagged.add(index[id(order[k])])
    found = len(flagged & bad) / len(bad)
    false = len(flagged - bad) / (len(dirty) - len(bad))
    assert found >= 0.95 and false <= 0.01, (found, false)
    assert worst(net, sol) <= 1.2 * ref, (worst(net, sol), ref)
    assert 0.85 < sol.s0 < 1.15


def test_an_inclinometer_on_the_body_fixes_the_vertical_of_a_free_network():
    """Distance-only network, datum free (seed 003 §6.5 test 5): without tilt the gauge is 6
    (translation, rotation); with the body's inclinometer the data fix the two horizontal rotation
    axes, the defect is 4, and the solution is the truth up to a translation and a turn about z:
    distances and height differences exact."""
    rng = np.random.default_rng(10)
    sensors = calsim.network(rng, n_hybrid=0, n_angles=0, n_distance=8)
    for s in sensors:
        s["position"][2] = rng.uniform(2.2, 3.2)
    poses = calsim.stations(rng, 12)
    obs = calsim.observe(rng, sensors, poses, samples=1, noise=False) + calsim.observe_tilt(rng, poses, noise=False)
    site = parse_site(calsim.site_document(sensors, rng, 0.05, 0.0, tilt=True), "cal.toml")
    plan = parse_plan(calsim.plan_document([s["id"] for s in sensors], datum="free", tilt=True), "plan.toml")
    net = Network(site, plan, obs)
    sol = net.solve()
    assert sol.converged and sol.chi2 < 1e-12 and sol.datum_defect == 4
    assert net.assigned.ignored == {} and sum(o.kind == "tilt" for o, _ in net.assigned.obs) == 12 * 3
    sens, _, _ = net.unpack(sol.x)
    P = np.array([sens[s["id"]][0] for s in sensors])
    T = np.array([s["position"] for s in sensors])
    dz = (P[:, 2:] - P[:, 2:].T) - (T[:, 2:] - T[:, 2:].T)
    assert np.abs(dz).max() < 1e-8
    D = np.linalg.norm(P[:, None] - P[None], axis=-1) - np.linalg.norm(T[:, None] - T[None], axis=-1)
    assert np.abs(D).max() < 1e-8


def test_the_inclinometer_sharpens_the_stations_orientation():
    rng = np.random.default_rng(11)
    sensors = calsim.network(rng)
    poses = calsim.stations(rng, 8)
    base = calsim.observe(rng, sensors, poses, samples=2)
    tilt = calsim.observe_tilt(rng, poses, sigma=5e-5, samples=2)
    site = parse_site(calsim.site_document(sensors, rng, 0.05, np.radians(2), held=["lt-1"], tilt=True), "c.toml")
    est = [s["id"] for s in sensors if s["id"] != "lt-1"]
    sig = {}
    for name, use_tilt in (("without", False), ("with", True)):
        plan = parse_plan(calsim.plan_document(est, n_stations=8, tilt=use_tilt), "p.toml")
        net = Network(site, plan, base + (tilt if use_tilt else []))
        sol = net.solve()
        c = net.layout.station_col["s1"]
        sig[name] = np.sqrt(np.diag(sol.Q)[c + 3 : c + 5])
        assert sol.converged and 0.8 < sol.s0 < 1.2
    assert np.all(sig["with"] < sig["without"]), sig


def test_a_calibrated_length_between_stations_fixes_the_scale():
    """Seed 003 eqs. 30–31 (and book §5.6's bar): cameras only, a body whose coordinates are known
    to 1 mm only, so the network's scale is weak; a 0.202 m and a 2.0 m bar between two stations'
    tips (σ 3 µm) each shrink the σ of a camera-to-camera distance, the longer bar most, and each
    bar's length is the fitted tips' distance within its σ."""
    rng = np.random.default_rng(13)
    sensors = calsim.network(rng, n_hybrid=0, n_angles=6, n_distance=0)
    poses = calsim.stations(rng, 10)
    poses[1] = (poses[0][0] + np.array([0.202, 0.0, 0.0]), poses[1][1])
    poses[3] = (poses[2][0] + np.array([0.0, 2.0, 0.0]), poses[3][1])
    obs = calsim.observe(rng, sensors, poses, samples=2)
    site = parse_site(calsim.site_document(sensors, rng, 0.02, np.radians(1), held=["cam-1"]), "c.toml")
    est = [s["id"] for s in sensors if s["id"] != "cam-1"]
    sigma_of = {}
    for name, lengths in (("none", []), ("short", [("s1", "s2", 0.202)]), ("long", [("s3", "s4", 2.0)])):
        doc = calsim.plan_document(est, n_stations=10, sigma=1e-3)
        doc["calibration"]["length"] = [{"a": a, "b": b, "d": d, "sigma": 3e-6} for a, b, d in lengths]
        net = Network(site, parse_plan(doc, "p.toml"), obs)
        sol = net.solve()
        assert sol.converged and 0.8 < sol.s0 < 1.2
        ca, cb = net.layout.sensor_col["cam-2"], net.layout.sensor_col["cam-5"]
        v = sol.x[ca : ca + 3] - sol.x[cb : cb + 3]
        u = v / np.linalg.norm(v)
        J = np.zeros(len(sol.x))
        J[ca : ca + 3], J[cb : cb + 3] = u, -u
        sigma_of[name] = float(np.sqrt(J @ sol.Q @ J))
        _, st, _ = net.unpack(sol.x)
        for a, b, d in lengths:
            assert abs(np.linalg.norm(st[a][0] - st[b][0]) - d) < 3 * 3e-6
    assert sigma_of["long"] < sigma_of["short"] < sigma_of["none"], sigma_of


def test_a_two_target_probe_has_five_dof_stations():
    """A body with its targets on its z axis (the MScMS-I probe's listeners A, B): the spin about
    the axis is not observed; it is held by a weak prior, the rest is solved (noise-free: exact)."""
    rng = np.random.default_rng(14)
    sensors = [s for s in calsim.network(rng, n_hybrid=0, n_angles=0, n_distance=10)]
    for s in sensors:
        s["position"][2] = rng.uniform(2.6, 3.2)
    body = {"A": [0.0, 0.0, 0.54], "B": [0.0, 0.0, 0.09]}
    old = dict(calsim.BODY)
    calsim.BODY.clear()
    calsim.BODY.update(body)
    try:
        poses = calsim.stations(rng, 14)
        obs = calsim.observe(rng, sensors, poses, samples=1, noise=False)
        plan_doc = calsim.plan_document([s["id"] for s in sensors[3:]], n_stations=14)
    finally:
        calsim.BODY.clear()
        calsim.BODY.update(old)
    site = parse_site(calsim.site_document(sensors, rng, 0.05, 0.0, held=[s["id"] for s in sensors[:3]]), "c.toml")
    net = Network(site, parse_plan(plan_doc, "p.toml"), obs)
    assert len(net.spin_held) == 14
    sol = net.solve()
    assert sol.converged and sol.chi2 < 1e-12
    sens, st, _ = net.unpack(sol.x)
    for s in sensors:
        assert np.linalg.norm(sens[s["id"]][0] - s["position"]) < 1e-8, s["id"]
    for k, (Xp, ang) in enumerate(poses):
        axis = rotation(*st[f"s{k + 1}"][1])[:, 2]
        assert np.linalg.norm(st[f"s{k + 1}"][0] - Xp) < 1e-8
        assert np.linalg.norm(axis - rotation(*ang)[:, 2]) < 1e-8


def test_a_one_target_body_is_refused():
    rng = np.random.default_rng(15)
    doc = calsim.plan_document(["us-*"])
    doc["calibration"]["body"][0]["targets"] = {"P1": [0.0, 0.0, 0.2]}
    sensors = calsim.network(rng)
    site = parse_site(calsim.site_document(sensors), "c.toml")
    with pytest.raises(CalibrationError, match="has one target"):
        Network(site, parse_plan(doc, "p.toml"), [])


def test_a_station_that_cannot_be_started_is_set_aside_and_named():
    """A station without any observation of its body (a live session's first, begun before the
    drivers were up) is set aside, named and counted; the others are solved. All of them: refused."""
    rng = np.random.default_rng(8)
    sensors, poses, net = _session(rng)
    obs = [o for o, st in net.assigned.obs if st != "s3"]
    again = Network(net.site, net.plan, obs)
    assert again.dropped_stations == {"s3": "no observation of its body's targets"}
    assert "s3" not in again.layout.station_col
    sol = again.solve()
    assert sol.converged
    with pytest.raises(CalibrationError, match="no station's body pose can be started"):
        Network(net.site, net.plan, [])
