"""The simulators' plain-float paths (issue 13: their byte generation is part of the measured setup)
equal the array forms they replace: the same pixels, sizes and noise draws, and the same poses."""

from __future__ import annotations

import copy
import math

import numpy as np

from lvmd.sensors.camera import CameraModel
from sims.wiimote import WiimoteCamera
from sims.workshop import CAMERA, _look_at
from sims.world import ProbeMotion


def test_a_cameras_blobs_in_floats_equal_the_array_form_noise_included():
    model = CameraModel.from_params(CAMERA)
    rng = np.random.default_rng(5)
    checked = seen = 0
    for k in range(6):
        a = 2 * math.pi * k / 6
        C = np.array([3.0 + 3.4 * math.cos(a), 2.5 + 2.9 * math.sin(a), 2.8])
        cam = WiimoteCamera(C, _look_at(C, [3.0, 2.5, 1.6]), model, lambda t: None, seed=k)
        for _ in range(200):
            # 1–5 markers in the working volume, some behind or beside the camera, some too far
            X = rng.uniform([-2.0, -2.0, 0.0], [8.0, 7.0, 3.5], (int(rng.integers(1, 6)), 3))
            twin = copy.deepcopy(cam)
            a_out, s_out = twin._seen_array(X), cam._seen_scalar(X)
            assert s_out == a_out, (X, s_out, a_out)
            assert cam.rng.random() == twin.rng.random(), "the noise stream moved on alike"
            checked += 1
            seen += len(a_out)
    assert checked == 1200 and seen > 300  # markers were in view often enough to mean something


def test_the_probe_pose_in_floats_follows_the_legs():
    m = ProbeMotion(speed=0.3, hold_s=0.5, seed=3)
    for t in np.linspace(0.0, 20.0, 401):
        p = m.pose(float(t))
        leg = next(g for g in reversed(m._legs) if t >= g[0])
        t0, A0, ax0, A1, ax1, dur = leg
        f = min(max((t - t0) / dur, 0.0), 1.0)
        ax = ax0 + (ax1 - ax0) * f
        ax = ax / np.linalg.norm(ax)
        A = A0 + (A1 - A0) * f
        assert np.allclose(p.A, A, rtol=0, atol=1e-15) and np.allclose(p.axis, ax, rtol=0, atol=1e-15)
        assert np.allclose(p.B, A - m.d_AB * ax, atol=1e-15) and np.allclose(p.V, A - m.d_AV * ax, atol=1e-15)
        assert p.moving == bool(np.any(A0 != A1))
