"""lvmd/calibration/from_capture.py (issue 31 item 4): still intervals from the angles, and the
resection that starts each base station's pose."""

from __future__ import annotations

import numpy as np

from lvmd.calibration.from_capture import resect, still_intervals
from lvmd.geometry import rotation
from lvmd.model import Observation


def _obs(t_s: float, target: str, theta: float, phi: float, sigma: float = 2e-5) -> Observation:
    return Observation("s", "lh2-1", target, int(t_s * 1e9), 0, "angles", {"theta": theta, "phi": phi},
                       np.eye(2) * sigma**2)  # fmt: skip


def test_two_still_intervals_around_a_move():
    rng = np.random.default_rng(5)
    obs = []
    for k in range(int(5.0 / 0.019)):
        t = k * 0.019
        drift = 0.0 if t < 2.0 else 0.01 * (t - 2.0) if t < 3.0 else 0.01
        for j in range(6):
            obs.append(_obs(t + j * 1e-4, f"d:{j}", 0.1 * j + drift + rng.normal(0, 2e-5), -0.2 + rng.normal(0, 2e-5)))
    got = still_intervals(obs, {f"d:{j}" for j in range(6)})
    assert len(got) == 2
    (a0, a1), (b0, b1) = got
    assert a0 < 0.3e9 and 1.6e9 < a1 < 2.0e9 and 3.0e9 < b0 < 3.4e9 and b1 > 4.6e9


def test_resection_recovers_a_pose_from_rays():
    rng = np.random.default_rng(8)
    points = rng.uniform(-0.05, 0.05, (7, 3))  # a tracker's photodiodes, m
    R = rotation(0.3, -0.5, 2.0)
    t = np.array([2.5, -0.4, 0.7])
    q = points @ R.T + t
    rays = q / np.linalg.norm(q, axis=1)[:, None]
    R_fit, t_fit = resect(points, rays)
    assert np.allclose(R_fit, R, atol=1e-8) and np.allclose(t_fit, t, atol=1e-7)
