"""`lvmd fuse` (DESIGN.md §9) as a separate process: JSONL in, JSONL out, bad lines reported."""

from __future__ import annotations

import subprocess
import sys

from lvmd.model import FusedPoint
from lvmd.tables import dump_site_toml
from sims.cricket import mscms1_world, site_document
from tests.support.pipeline import observations_from_world


def test_fuse_stream_matches_truth_and_reports_bad_lines(tmp_path):
    world = mscms1_world(seed=5, clean=True)
    site, obs, _ = observations_from_world(world, 20.0)
    site_path = tmp_path / "site.toml"
    site_path.write_text(dump_site_toml(site_document(world, {l.device_id: "loop://" for l in world.listeners})))
    lines = [o.to_json() for o in obs]
    lines.insert(10, "{not json")
    lines.insert(20, lines[0].replace('"sensor":"us-', '"sensor":"nope-'))
    res = subprocess.run([sys.executable, "-m", "lvmd.cli", "fuse", "--site", str(site_path)],
                         input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=120)
    assert res.returncode == 1, res.stderr
    assert "line 11: " in res.stderr and "not valid JSON" in res.stderr
    assert "line 21: " in res.stderr and "not declared" in res.stderr
    points = [FusedPoint.from_json(l) for l in res.stdout.splitlines()]
    tips = [p for p in points if p.target == "V" and p.x is not None]
    assert len(tips) > 20
    assert [p.t_ns for p in points if p.target == "A"] == sorted(p.t_ns for p in points if p.target == "A")
    # the held-still start of the scenario: every accepted tip within 4σ radially of the truth
    import numpy as np
    first = world.motion.pose(0.0)
    still = [p for p in tips if p.t_ns < 7e9 and p.verdict == "accepted"]
    assert still
    for p in still:
        e = p.x - first.V
        assert e @ np.linalg.solve(p.cov, e) < 25.0


def test_fuse_help_and_clean_exit(tmp_path):
    res = subprocess.run([sys.executable, "-m", "lvmd.cli", "fuse", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "line number" in res.stdout
    res = subprocess.run([sys.executable, "-m", "lvmd.cli", "fuse", "--site", str(tmp_path / "none.toml")],
                         input="", capture_output=True, text=True)
    assert res.returncode == 2 and "cannot read" in res.stderr


def _mixed_site_and_obs(tmp_path, rng):
    """A site with two trackers (hybrid), three cameras (one system, angles) and four distance
    sensors (each its own system); one target measured 30 times."""
    import json

    import numpy as np

    from lvmd.geometry import rotation
    from lvmd.model import Observation
    sensors = [("lt-1", "LT1", "hybrid", [0, 0, 1.5], [0, 0, 0.3]), ("lt-2", "LT2", "hybrid", [8, 1, 1.4], [0, 0, 2.5]),
               ("cam-1", "PS", "angles", [1, 6, 3], [2.8, 0, 0]), ("cam-2", "PS", "angles", [4, 6, 3], [2.8, 0, 0]),
               ("cam-3", "PS", "angles", [7, 6, 3], [2.8, 0, 0])] + \
              [(f"ifm-{k}", f"IFM{k}", "distance", p, [0, 0, 0]) for k, p in
               enumerate([[0, 8, 4], [8, 8, 4.5], [0, -2, 5], [8, -2, 4]])]
    sig = {"hybrid": {"d": 1e-5, "d_rel": 2.5e-6, "theta": 1.4e-5, "phi": 1.4e-5},
           "angles": {"theta": 5e-5, "phi": 5e-5}, "distance": {"d": 1e-5}}
    doc = {"site": {"name": "mixed", "epoch_window_s": 0.01},
           "sensor": [{"id": i, "system": s, "kind": k, "position": p, "rotation": r, "sigma": sig[k]}
                      for i, s, k, p, r in sensors]}
    site_path = tmp_path / "mixed.toml"
    site_path.write_text(dump_site_toml(doc))
    X = np.array([4.0, 3.0, 1.0])
    lines = []
    for e in range(30):
        for i, s, k, p, r in sensors:
            R = rotation(*r)
            loc = R.T @ (X - np.array(p, float))
            rho = np.linalg.norm(loc)
            th, ph = np.arctan2(loc[1], loc[0]), np.arcsin(loc[2] / rho)
            sd = sig[k].get("d", 0) + sig[k].get("d_rel", 0) * rho
            if k == "distance":
                vals, cov = {"d": rho + rng.normal(0, sd)}, [[sd**2]]
            elif k == "angles":
                sa = sig[k]["theta"]
                vals, cov = {"theta": th + rng.normal(0, sa), "phi": ph + rng.normal(0, sa)}, np.eye(2) * sa**2
            else:
                sa = sig[k]["theta"]
                vals = {"d": rho + rng.normal(0, sd), "theta": th + rng.normal(0, sa), "phi": ph + rng.normal(0, sa)}
                cov = np.diag([sd**2, sa**2, sa**2])
            o = Observation("mixed", i, "P", 10**9 + e * 10**8, e, k, vals, np.asarray(cov, float))
            lines.append(json.dumps(o.to_dict()))
    return site_path, "\n".join(lines) + "\n", X


def test_fuse_every_kind_both_methods(tmp_path):
    import numpy as np
    site_path, src, X = _mixed_site_and_obs(tmp_path, np.random.default_rng(1))
    out = {}
    for method in ("cooperative", "competitive"):
        res = subprocess.run([sys.executable, "-m", "lvmd.cli", "fuse", "--site", str(site_path), "--method", method],
                             input=src, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        out[method] = [FusedPoint.from_json(l) for l in res.stdout.splitlines()]
        assert len(out[method]) == 30
    coop, comp = out["cooperative"], out["competitive"]
    assert all(p.verdict == "accepted" or p.x is not None for p in coop)
    assert {s for s in coop[0].sensors} == {"lt-1", "lt-2", "cam-1", "cam-2", "cam-3", "ifm-0", "ifm-1", "ifm-2", "ifm-3"}
    nees = [(p.x - X) @ np.linalg.solve(p.cov, p.x - X) for p in coop]
    assert np.mean(nees) < 3 + 3 * np.sqrt(6 / 30)
    # competitive: the interferometers cannot localise alone and are named; LT1, LT2, PS are used
    chk = next(c for c in comp[0].checks if c.name == "competitive_systems")
    assert sorted(chk.offending) == ["IFM0", "IFM1", "IFM2", "IFM3"] and chk.statistic == 3
    assert not any(s.startswith("ifm") for s in comp[0].sensors)
    # cooperative uses the distances the competitive method must drop: it is at least as precise
    assert np.trace(coop[0].cov) <= np.trace(comp[0].cov)


def test_fuse_unlabelled_camera_blobs(tmp_path):
    """Camera observations with target null (DESIGN.md §5): matched by epipolar geometry and
    triangulated; two markers per epoch come out as blob-1, blob-2 at the right places."""
    import json

    import numpy as np

    from lvmd.model import Observation
    from lvmd.sensors.camera import CameraModel
    rng = np.random.default_rng(9)
    cam = CameraModel()
    cams = []
    for k in range(4):
        a = 2 * np.pi * k / 4 + 0.3
        C = np.array([3 * np.cos(a), 3 * np.sin(a), 3.0])
        z = np.array([0, 0, 1.0]) - C
        z /= np.linalg.norm(z)
        x = np.cross([0, 0, 1.0], z)
        x /= np.linalg.norm(x)
        cams.append((f"cam-{k}", C, np.column_stack([x, np.cross(z, x), z])))
    # the site stores (ω, φ, κ); recover them from R = Rx(ω) Ry(φ) Rz(κ) (seed 000 eq. 6)
    def angles_of(R):
        phi = np.arcsin(R[0, 2])
        return [float(np.arctan2(-R[1, 2], R[2, 2])), float(phi), float(np.arctan2(-R[0, 1], R[0, 0]))]
    doc = {"site": {"name": "cams", "epoch_window_s": 0.005},
           "sensor": [{"id": n, "kind": "angles", "position": list(C), "rotation": angles_of(R),
                       "sigma": {"theta": 1e-3, "phi": 1e-3}} for n, C, R in cams]}
    site_path = tmp_path / "cams.toml"
    site_path.write_text(dump_site_toml(doc))
    markers = np.array([[-0.4, 0.2, 1.0], [0.5, -0.3, 1.2]])
    lines = []
    for e in range(10):
        for n, C, R in cams:
            uv = cam.project((markers - C) @ R) + rng.normal(0, 0.5, (2, 2))
            ang, cov = cam.pixels_to_angles(uv)
            for j in rng.permutation(2):
                o = Observation("cams", n, None, 10**9 + e * 10**8 + 1000, e, "angles",
                                {"theta": float(ang[j, 0]), "phi": float(ang[j, 1])}, cov[j],
                                raw={"u": float(uv[j, 0]), "v": float(uv[j, 1])})
                lines.append(json.dumps(o.to_dict()))
    res = subprocess.run([sys.executable, "-m", "lvmd.cli", "fuse", "--site", str(site_path)],
                         input="\n".join(lines) + "\n", capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    pts = [FusedPoint.from_json(l) for l in res.stdout.splitlines()]
    assert len(pts) == 20 and {p.target for p in pts} == {"blob-1", "blob-2"}
    for p in pts:
        truth = markers[int(np.argmin(np.linalg.norm(markers - p.x, axis=1)))]
        assert p.verdict == "accepted" and len(p.sensors) == 4
        e = p.x - truth
        assert e @ np.linalg.solve(p.cov, e) < 16.0
