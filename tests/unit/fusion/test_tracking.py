"""Dynamic and static modes (DESIGN.md §11, issue 5 items 2–3): the EKF is consistent (NEES ≈ 3 on
truth drawn from its own motion model), order-independent within its history, gates blunders,
and its error grows much less with speed than epoch fusion's (the book's robot protocol, A5);
static averaging is honest and detects motion."""

from __future__ import annotations

import io
import json
import sys

import numpy as np
import pytest

from lvmd.fusion.core import FusionCore
from lvmd.fusion.offline import fuse_stream
from lvmd.fusion.tracking import transition
from lvmd.geometry import cartesian_to_spherical, rotation, to_local
from lvmd.model import Observation
from lvmd.site import parse_site
from sims import robot
from tests.support import ROOT

sys.path.insert(0, str(ROOT / "scripts"))


def _fuse(site, obs):
    out = io.StringIO()
    fuse_stream(site, io.StringIO("".join(o.to_json() + "\n" for o in obs)), out)
    return [json.loads(line) for line in out.getvalue().splitlines()]


def _cv_truth_obs(rng, txs, seconds, q, v0=None):
    """Observations of a target whose true motion is the tracker's own model (white-noise
    acceleration of PSD q), sampled exactly at every observation time; initial velocity `v0`
    (default drawn with σ 5 cm/s)."""
    events = sorted((float(tt), i) for i, t in enumerate(txs) for tt in t.phase_s + np.arange(0, seconds, 1 / t.rev_hz))
    s = np.concatenate([robot.CENTRE, rng.normal(0, 0.05, 3) if v0 is None else np.asarray(v0, float)])
    prev, truth, obs = 0.0, [], []
    for k, (tt, i) in enumerate(events):
        F, Q = transition(tt - prev, q)
        s = F @ s + rng.multivariate_normal(np.zeros(6), Q)
        prev = tt
        tx = txs[i]
        _, th, ph = cartesian_to_spherical(to_local(rotation(*tx.angles), tx.position, s[:3]))
        t_ns = robot.T0_NS + int(round(tt * 1e9))
        obs.append(Observation("robot", tx.id, "R", t_ns, k, "angles",
                               {"theta": float(th) + rng.normal(0, robot.SIGMA_ANGLE),
                                "phi": float(ph) + rng.normal(0, robot.SIGMA_ANGLE)},
                               np.eye(2) * robot.SIGMA_ANGLE**2, {}))
        truth.append((t_ns, s[:3].copy()))
    return obs, dict(truth)


@pytest.mark.slow  # a Monte Carlo honesty check: the fast layer leaves it to the whole suite
def test_tracker_covariance_is_honest_nees_near_3():
    """NEES of tracked points at 0.5 s spacing over 60 independent runs; under a consistent filter
    each is χ²(3): mean 3, SD √(6/n)."""
    q = 0.15**2
    nees = []
    for run in range(60):
        rng = np.random.default_rng(100 + run)
        txs = robot.network(rng)
        obs, truth = _cv_truth_obs(rng, txs, 2.6, q)
        site = parse_site(robot.site_document(txs, "dynamic", accel=0.15))
        pts = [p for p in _fuse(site, obs) if p["method"] == "tracked"]
        for k in range(60, len(pts), 90):          # from ≈ 0.33 s (track settled), every ≈ 0.5 s
            p = pts[k]
            e = np.array(p["x"]) - truth[p["t_ns"]]
            nees.append(float(e @ np.linalg.solve(np.array(p["cov"]), e)))
    n = len(nees)
    assert n >= 240
    assert abs(np.mean(nees) - 3.0) < 4 * np.sqrt(6.0 / n), np.mean(nees)


def test_a_fast_target_starts_its_track_at_once_and_the_track_is_honest():
    """At 1 m/s (the book robot's top speed) every 20 ms epoch fails the energy test by the motion
    alone; the track starts from such an epoch with its covariance × s0² (tracking.start_covariance)
    within the first revolutions, and the tracked points are still χ²(3) after it settles. (Before,
    a track waited for an accepted epoch: 6 of these 20 runs never started one in 2.6 s.)"""
    q = 0.15**2
    nees, starts = [], []
    for run in range(20):
        rng = np.random.default_rng(500 + run)
        txs = robot.network(rng)
        obs, truth = _cv_truth_obs(rng, txs, 2.6, q, v0=[1.0, 0.6, 0.0])
        site = parse_site(robot.site_document(txs, "dynamic", accel=0.15))
        pts = _fuse(site, obs)
        tracked = [p for p in pts if p["method"] == "tracked"]
        assert any(p["verdict"] == "rejected" and p["method"] != "tracked" for p in pts), "the epochs fail D3"
        starts.append((tracked[0]["t_ns"] - robot.T0_NS) / 1e9 if tracked else np.inf)
        for k in range(60, len(tracked), 90):
            p = tracked[k]
            e = np.array(p["x"]) - truth[p["t_ns"]]
            nees.append(float(e @ np.linalg.solve(np.array(p["cov"]), e)))
    assert max(starts) < 0.2, starts
    n = len(nees)
    assert n >= 80
    assert abs(np.mean(nees) - 3.0) < 4 * np.sqrt(6.0 / n), np.mean(nees)


def test_which_epoch_points_may_start_a_track():
    from lvmd.fusion.tracking import start_covariance
    from lvmd.model import Check, FusedPoint

    def point(verdict, s0, *failed):
        checks = [Check(n, 1.0, 0.5, 0.01, 3, n not in failed, [], "") for n in ("observability", "energy", "sigma")]
        return FusedPoint("s", "A", 0, np.zeros(3), np.eye(3) * 1e-8, "cooperative", [], 5, 7, 1.0, s0, 3, verdict,
                          checks)

    assert np.allclose(start_covariance(point("accepted", 0.9), {"sigma"}), np.eye(3) * 1e-8)
    assert np.allclose(start_covariance(point("rejected", 5.0, "energy", "sigma"), {"sigma"}), np.eye(3) * 25e-8)
    assert start_covariance(point("rejected", 5.0, "energy", "sigma"), set()) is None  # sigma decides here
    assert start_covariance(point("rejected", 5.0, "observability"), {"sigma"}) is None
    assert start_covariance(point("rejected", None, "energy"), {"sigma"}) is None


def _in_order_and_delayed(seed: int, delay_ns):
    """Two cores fed the same robot observations: in time order, and with `delay_ns(k, obs)` added
    to each observation's arrival."""
    rng = np.random.default_rng(seed)
    txs = robot.network(rng)
    X, _ = robot.line_motion(0.3)
    obs = robot.observe(txs, X, 3.0, rng)
    site = parse_site(robot.site_document(txs, "dynamic"))
    a, b = FusionCore(site), FusionCore(site)
    for o in obs:
        a.add(o)
    for _, k in sorted((o.t_ns + delay_ns(k, o), k) for k, o in enumerate(obs)):
        b.add(obs[k])
    return a, b, obs


def test_out_of_order_arrivals_within_the_history_give_the_in_order_track():
    # every 7th observation arrives 20 ms late (after ≈ 3 others: re-run exactly)
    late = set(range(50, 10_000, 7))
    a, b, obs = _in_order_and_delayed(7, lambda k, o: 20_000_000 if k in late else 0)
    late = {k for k in late if k < len(obs)}
    ta, tb = a.tracker.tracks["R"], b.tracker.tracks["R"]
    assert b.tracker.counters["reordered"] >= len(late) - 2 and b.tracker.counters["late"] == 0
    assert ta.t_ns == tb.t_ns
    np.testing.assert_allclose(tb.s, ta.s, rtol=0, atol=1e-9)
    np.testing.assert_allclose(tb.P, ta.P, rtol=1e-6, atol=1e-15)


def test_observations_far_out_of_order_are_retrodicted_close_to_the_in_order_track():
    """Rotary-laser revolutions reported 60 ms late behind a 1 kHz tracker-like stream: too many
    later observations to re-run, so they update the present state through X − lag·Ẋ. The track
    stays within its own σ of the in-order one, and no observation is lost."""
    # every tx-1 observation arrives 60 ms late, behind ≈ 10 later ones of the other transmitters
    a, b, _ = _in_order_and_delayed(11, lambda k, o: 60_000_000 if o.sensor == "tx-1" and k > 50 else 0)
    ta, tb = a.tracker.tracks["R"], b.tracker.tracks["R"]
    assert b.tracker.counters["retrodicted"] > 100 and b.tracker.counters["late"] == 0
    d = tb.s[:3] - ta.s[:3]
    worst = float(np.sqrt(d @ np.linalg.solve(ta.P[:3, :3], d)))
    assert worst < 1.0          # within 1 σ of the exact track
    assert np.trace(tb.P[:3, :3]) < 1.5 * np.trace(ta.P[:3, :3])


def test_a_blunder_is_gated_named_and_does_not_pull_the_track():
    rng = np.random.default_rng(8)
    txs = robot.network(rng)
    X, _ = robot.line_motion(0.1)
    obs = robot.observe(txs, X, 2.0, rng)
    bad = obs[200]
    bad.values["theta"] += 200 * robot.SIGMA_ANGLE
    pts = [p for p in _fuse(parse_site(robot.site_document(txs, "dynamic")), obs) if p["method"] == "tracked"]
    after = [p for p in pts if p["t_ns"] > bad.t_ns]
    gate = next(c for c in after[0]["checks"] if c["name"] == "gate")
    assert gate["offending"] == [bad.sensor] and "1 observation(s) gated" in gate["detail"]
    worst = max(np.linalg.norm(np.array(p["x"]) - robot.truth_at(X, p["t_ns"])) for p in after[:20])
    assert worst < 1.5e-3        # a 200σ angle (≈ 33 mm across at 6.5 m) left out


def test_robot_protocol_dynamic_error_grows_much_less_with_speed_than_epoch_fusion():
    """Book A5 shape: epoch fusion of transmitters measured at different instants degrades with
    speed; the tracker, taking each at its own time, hardly does."""
    from robot_protocol import errors
    rms = {(m, v): float(np.sqrt(np.mean(errors(m, v, 6.0, 3, accepted_only=False) ** 2)))
           for m in ("epoch", "dynamic") for v in (0.01, 1.0)}
    assert rms[("epoch", 1.0)] > 5 * rms[("epoch", 0.01)]
    assert rms[("dynamic", 1.0)] < 1.5 * rms[("dynamic", 0.01)]
    assert rms[("dynamic", 1.0)] < 0.25 * rms[("epoch", 1.0)]


def _static_site(txs, period=1.0):
    doc = robot.site_document(txs, "static")
    doc["fusion"]["static_period_s"] = period
    return parse_site(doc)


def test_static_mode_averages_honestly_and_passes_stillness_for_a_still_target():
    """1 s averages of a still target: NEES of the averages ≈ 3, stillness fails ≈ α."""
    nees, still_fail, n_avg = [], 0, 0
    for run in range(12):
        rng = np.random.default_rng(200 + run)
        txs = robot.network(rng)
        x0 = robot.CENTRE + rng.normal(0, 0.3, 3)
        obs = robot.observe(txs, lambda t: np.broadcast_to(x0, np.shape(t) + (3,)).copy(), 10.0, rng)
        for p in _fuse(_static_site(txs), obs):
            if p["x"] is None:
                continue
            n_avg += 1
            e = np.array(p["x"]) - x0
            nees.append(float(e @ np.linalg.solve(np.array(p["cov"]), e)))
            still_fail += not next(c for c in p["checks"] if c["name"] == "stillness")["passed"]
            assert next(c for c in p["checks"] if c["name"] == "static_average")["statistic"] >= 30
    assert n_avg >= 100
    assert abs(np.mean(nees) - 3.0) < 4 * np.sqrt(6.0 / len(nees)), np.mean(nees)
    assert still_fail / n_avg < 0.05 + 4 * np.sqrt(0.05 * 0.95 / n_avg)


def test_static_mode_rejects_a_target_that_moves_during_the_period():
    rng = np.random.default_rng(9)
    txs = robot.network(rng)
    X, _ = robot.line_motion(0.01)                     # 10 mm/s: 10 mm over a 1 s average
    pts = [p for p in _fuse(_static_site(txs), robot.observe(txs, X, 6.0, rng)) if p["x"] is not None]
    assert pts and all(p["verdict"] == "rejected" for p in pts)
    assert all(not next(c for c in p["checks"] if c["name"] == "stillness")["passed"] for p in pts)


def test_a_tip_is_made_at_the_newer_tracks_time_with_a_positive_definite_covariance():
    """The probe's two tracks at different times: the older one is predicted forward to the newer
    one's time, whichever of the two was just updated. (Predicting the newer one back added a
    negative Q(Δt < 0): tips of a target updated out of order had indefinite covariances.)"""
    from lvmd.fusion.tracking import Tracker
    from lvmd.model import FusedPoint

    site = parse_site({"site": {"name": "lab"}, "fusion": {"mode": "dynamic", "dynamic_accel": 2.0},
                       "sensor": [{"id": "s1", "kind": "distance", "position": [0, 0, 3], "sigma": {"d": 0.003}}],
                       "probe": [{"id": "p", "targets": ["A", "B"], "tip": "V", "d_AB": 0.45, "d_AV": 0.54}]})
    tracker = Tracker(site)
    cov = np.eye(3) * 1e-8
    for target, x, t_ns in (("A", [1.0, 2.0, 1.0], 1_000_000_000), ("B", [1.0, 2.0, 0.55], 1_050_000_000)):
        tracker.start(FusedPoint("lab", target, t_ns, np.array(x), cov, "cooperative", [], 3, 0, None, None, 0,
                                 "accepted", []))
    for just_updated in ("A", "B"):                  # A is 50 ms older than B either way
        tip = tracker._tip(just_updated, tracker.tracks[just_updated])
        assert tip is not None and tip.t_ns == 1_050_000_000
        assert np.linalg.eigvalsh(tip.cov).min() > 0
        # A predicted 50 ms forward: its position variance grows by q Δt³/3 + σ_v² Δt² per axis
        var_A = 1e-8 + 4.0 * 0.05**3 / 3 + 1.0 * 0.05**2
        t = 0.54 / 0.45
        np.testing.assert_allclose(tip.cov[0, 0], (1 - t) ** 2 * var_A + t * t * 1e-8, rtol=1e-9)
