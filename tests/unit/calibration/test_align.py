"""`lvmd align`'s Helmert fit (lvmd.calibration.align): the transformation back from noisy points
within its own covariance (NEES over 300 fits ~ χ²(7)), a blunder set aside by the robust fit, and
poses and their covariance carried into the reference frame."""

from __future__ import annotations

import numpy as np

from lvmd.calibration.align import helmert, transform_pose, transform_pose_cov
from lvmd.geometry import angles_of, rotation


def _data(rng, n=12, sigma=1e-3):
    X = rng.uniform(-5, 5, (n, 3))
    R, t, s = rotation(0.3, -0.2, 2.0), np.array([10.0, -4.0, 1.5]), 1.0002
    Y = s * X @ R.T + t + rng.normal(0, sigma, (n, 3))
    S = np.broadcast_to(np.eye(3) * sigma**2, (n, 3, 3))
    return X, Y, S, R, t, s


def test_the_transformation_is_recovered_within_its_covariance():
    rng = np.random.default_rng(5)
    nees = []
    for _ in range(300):
        X, Y, S, R, t, s = _data(rng)
        h = helmert(X, Y, np.zeros_like(S), S, scale=True)
        dR = h.R @ R.T
        rv = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
        e = np.concatenate([h.t - t, rv, [np.log(h.s / s)]])
        nees.append(float(e @ np.linalg.solve(h.cov, e)))
    assert abs(np.mean(nees) - 7) < 3 * np.sqrt(14 / 300), np.mean(nees)


def test_a_blunder_is_set_aside_by_the_robust_fit():
    rng = np.random.default_rng(6)
    X, Y, S, R, t, s = _data(rng)
    Y[4] += [0.05, 0, 0]     # 50 σ
    plain = helmert(X, Y, None, S, scale=True)
    robust = helmert(X, Y, None, S, scale=True, robust=True)
    assert robust.outliers == [4] and plain.outliers == []
    assert np.linalg.norm(robust.t - t) < np.linalg.norm(plain.t - t)
    assert robust.chi2 / robust.dof < 2.0 < plain.chi2 / plain.dof


def test_poses_and_their_covariance_are_carried_into_the_frame():
    rng = np.random.default_rng(7)
    X, Y, S, R, t, s = _data(rng, sigma=1e-9)
    h = helmert(X, Y, None, S, scale=True)
    pos, ang = np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3])
    p2, a2 = transform_pose(h, pos, ang)
    np.testing.assert_allclose(p2, s * R @ pos + t, atol=1e-6)
    np.testing.assert_allclose(rotation(*a2), R @ rotation(*ang), atol=1e-8)
    # the covariance: sample poses from it, transform each, compare the sample covariance
    C = np.diag([1e-6, 2e-6, 3e-6, 1e-6, 2e-6, 1e-6])
    draws = rng.multivariate_normal(np.concatenate([pos, ang]), C, 4000)
    out = np.array([np.concatenate(transform_pose(h, d[:3], d[3:])) for d in draws])
    emp = np.cov(out.T)
    np.testing.assert_allclose(transform_pose_cov(h, C, ang), emp, atol=3e-7)
    assert np.allclose(angles_of(rotation(*a2)), a2)


def test_lvmd_align_fits_and_carries_a_site_across(tmp_path, capsys):
    import json

    from lvmd.cli.main import main
    from lvmd.model import FusedPoint
    from lvmd.site import load_site
    from lvmd.tables import dump_site_toml

    rng = np.random.default_rng(8)
    X, Y, S, R, t, s = _data(rng, n=8, sigma=1e-4)

    def lines(P):
        return "".join(FusedPoint("lab", f"T{i}", 1, p, np.eye(3) * 1e-8, "cooperative", [], 3, 0, None, None, 1,
                                  "accepted").to_json() + "\n" for i, p in enumerate(P))

    (tmp_path / "here.jsonl").write_text(lines(X))
    (tmp_path / "ref.jsonl").write_text(lines(Y))
    (tmp_path / "site.toml").write_text(dump_site_toml({"site": {"name": "lab"}, "sensor": [
        {"id": "cam", "kind": "angles", "position": [1.0, 2.0, 3.0], "rotation": [0.1, 0.2, 0.3],
         "sigma": {"theta": 1e-4, "phi": 1e-4}, "pose_cov": (np.eye(6) * 1e-6).tolist()}]}))
    rc = main(["align", "--points", str(tmp_path / "here.jsonl"), "--reference", str(tmp_path / "ref.jsonl"),
               "--scale", "--site", str(tmp_path / "site.toml"), "--site-out", str(tmp_path / "out.toml")])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["schema"] == "lvm.helmert/1" and len(doc["targets"]) == 8 and abs(doc["scale"] - s) < 1e-4
    cam = load_site(tmp_path / "out.toml").sensors["cam"]
    np.testing.assert_allclose(cam.position, s * R @ [1.0, 2.0, 3.0] + t, atol=1e-3)
    np.testing.assert_allclose(rotation(*cam.rotation_angles), R @ rotation(0.1, 0.2, 0.3), atol=1e-4)
    assert cam.pose_cov.shape == (6, 6)


def test_collinear_common_targets_are_named_not_a_singular_matrix(tmp_path, capsys):
    """Issue 34 item 2's class: a fit the points cannot determine says why (was "the fit failed:
    Singular matrix")."""
    from lvmd.cli.main import main
    from lvmd.model import FusedPoint

    def lines(P):
        return "".join(FusedPoint("lab", f"T{i}", 1, np.asarray(p, float), np.eye(3) * 1e-8, "cooperative", [], 3, 0,
                                  None, None, 1, "accepted").to_json() + "\n" for i, p in enumerate(P))

    line = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]
    (tmp_path / "here.jsonl").write_text(lines(line))
    (tmp_path / "ref.jsonl").write_text(lines([[x + 0.1, y, z] for x, y, z in line]))
    rc = main(["align", "--points", str(tmp_path / "here.jsonl"), "--reference", str(tmp_path / "ref.jsonl")])
    err = capsys.readouterr().err
    assert rc == 2 and "lie on one line" in err and "T0, T1, T2" in err, err
