"""Rigid bodies live (issue 12 item 1; lvmd.fusion.bodies): a [[body]]'s 6-DoF pose per epoch from
all its targets' observations and its inclinometer in one GLS, with honest covariance (pose NEES
~ χ²(6), tip NEES ~ χ²(3) over 200 epochs), the inclinometer sharpening the tilt, and the body's
observations grouped into one epoch by the offline path (`lvmd fuse`)."""

from __future__ import annotations

import numpy as np

from lvmd.fusion.engine import fuse_epochs
from lvmd.fusion.epochs import Epoch
from lvmd.fusion.equations import tilt_of
from lvmd.fusion.offline import fuse_observations
from lvmd.geometry import cartesian_to_spherical, rotation, to_local
from lvmd.model import Observation
from lvmd.site import parse_site

TARGETS = {"P1": [0.0, 0.0, 0.25], "P2": [0.12, 0.0, 0.30], "P3": [0.0, 0.10, 0.35], "P4": [-0.08, -0.06, 0.28]}
CAMS = [("cam-1", [0.0, 0.0, 3.0], [np.pi, -0.4, 0.0]), ("cam-2", [5.0, 0.0, 3.0], [np.pi, 0.4, 1.0]),
        ("cam-3", [2.5, 5.0, 3.0], [np.pi + 0.5, 0.0, 2.0])]
SA, ST = 2e-4, 1e-4     # camera σ (rad), inclinometer σ (rad)
MOUNT = [0.0, 0.0, 0.3]


def _site(tilt: bool = True):
    doc = {"site": {"name": "lab"}, "sensor": [
        {"id": c, "kind": "angles", "position": p, "rotation": a, "sigma": {"theta": SA, "phi": SA}} for c, p, a in CAMS]
        + [{"id": "incl-1", "kind": "tilt", "position": [0.0, 0.0, 0.0]}],
        "body": [{"id": "probe", "targets": TARGETS, "tip": "V", "tip_offset": [0.0, 0.0, 0.0],
                  **({"tilt": "incl-1", "tilt_rotation": MOUNT} if tilt else {})}]}
    return parse_site(doc, "lab.toml")


def _observe(rng, X_P, ang, t_ns=1):
    Rp = rotation(*ang)
    out = []
    for label, p in TARGETS.items():
        X = Rp @ np.array(p) + X_P
        for cid, pos, a in CAMS:
            _, th, ph = cartesian_to_spherical(to_local(rotation(*a), np.array(pos), X))
            e = rng.normal(0, SA, 2)
            out.append(Observation("lab", cid, label, t_ns, 0, "angles", {"theta": float(th) + e[0], "phi": float(ph) + e[1]},
                                   np.eye(2) * SA * SA, {}))
    roll, pitch = tilt_of(Rp @ rotation(*MOUNT)) + rng.normal(0, ST, 2)
    out.append(Observation("lab", "incl-1", "A", t_ns, 0, "tilt", {"roll": float(roll), "pitch": float(pitch)},
                           np.eye(2) * ST * ST, {}))
    return out


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_the_pose_and_tip_are_honest():
    rng = np.random.default_rng(12)
    site = _site()
    nees_pose, nees_tip = [], []
    runs = 200
    for _ in range(runs):
        X_P = np.array([rng.uniform(1.5, 3.5), rng.uniform(1.5, 3.5), rng.uniform(0.8, 1.4)])
        ang = np.array([rng.normal(0, 0.2), rng.normal(0, 0.2), rng.uniform(-np.pi, np.pi)])
        ep = Epoch(group="probe", targets=tuple(TARGETS), t_first_ns=1, observations=_observe(rng, X_P, ang))
        (rep,) = fuse_epochs(site, [ep])
        (pose,) = rep.poses
        assert pose.verdict in ("accepted", "rejected") and pose.pose is not None
        e = np.concatenate([pose.pose[:3] - X_P, _wrap(pose.pose[3:] - ang)])
        nees_pose.append(float(e @ np.linalg.solve(pose.cov, e)))
        tip = next(p for p in rep.points if p.target == "V")
        d = tip.x - X_P
        nees_tip.append(float(d @ np.linalg.solve(tip.cov, d)))
        assert {p.target for p in rep.points} == {*TARGETS, "V"}
    assert abs(np.mean(nees_pose) - 6) < 3 * np.sqrt(12 / runs), np.mean(nees_pose)
    assert abs(np.mean(nees_tip) - 3) < 3 * np.sqrt(6 / runs), np.mean(nees_tip)


def test_the_inclinometer_sharpens_the_tilt():
    rng = np.random.default_rng(3)
    X_P, ang = np.array([2.5, 2.5, 1.0]), np.array([0.1, -0.05, 0.7])
    obs = _observe(rng, X_P, ang)
    with_tilt = fuse_epochs(_site(True), [Epoch("probe", tuple(TARGETS), 1, obs)])[0].poses[0]
    without = fuse_epochs(_site(False), [Epoch("probe", tuple(TARGETS), 1, [o for o in obs if o.kind != "tilt"])])[0]
    without_pose = without.poses[0]
    assert with_tilt.dof == without_pose.dof + 2
    s_with = np.sqrt(np.diag(with_tilt.cov)[3:5])
    s_without = np.sqrt(np.diag(without_pose.cov)[3:5])
    assert np.all(s_with < s_without), (s_with, s_without)


def test_lvmd_fuse_groups_a_bodys_observations_into_one_epoch():
    rng = np.random.default_rng(4)
    site = _site()
    obs = _observe(rng, np.array([2.0, 2.0, 1.0]), np.array([0.0, 0.1, 0.2]), t_ns=10**18)
    points, bad, remarks = [], [], []
    fuse_observations(site, list(enumerate(obs, 1)), points.append, lambda n, m: bad.append(m),
                      lambda t, m: remarks.append(m))
    assert not bad and not remarks, (bad, remarks)
    assert sorted(p.target for p in points) == sorted([*TARGETS, "V"])
    assert all(p.n_obs == len(obs) for p in points)       # one epoch: every observation, tilt too
