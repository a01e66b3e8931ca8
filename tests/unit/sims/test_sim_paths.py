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


def _hits_by_root_finding(tx, s):
    """The fan hits found numerically (the simulator's former method): sign changes of the fan
    plane's equation on a 25-point grid of ψ, refined by brentq, the first on the emitting half."""
    from scipy.optimize import brentq

    out = []
    for lam, gam in zip(tx.tilt, tx.gamma, strict=True):
        def f(psi, lam=lam, gam=gam):
            a = psi - gam
            return math.sin(lam) * s[2] - math.cos(lam) * (-math.sin(a) * s[0] + math.cos(a) * s[1])
        grid = np.linspace(0.0, 2 * math.pi, 25)
        vals = np.array([f(g) for g in grid])
        hit = None
        for i in np.nonzero((vals[:-1] * vals[1:] <= 0) & (vals[:-1] != vals[1:]))[0]:
            r = brentq(f, grid[i], grid[i + 1], xtol=1e-13)
            if math.cos(r - gam) * s[0] + math.sin(r - gam) * s[1] > 0:
                hit = r
                break
        out.append(hit)
    return out


def test_the_fan_hits_in_closed_form_equal_the_root_finders():
    from sims.rlat import default_network

    rng = np.random.default_rng(9)
    net = default_network(seed=2)
    hits = 0
    for tx in net.transmitters:
        for _ in range(300):
            s = rng.normal(size=3)
            s[2] *= 0.3  # mostly near the horizon, where the fans are
            s /= np.linalg.norm(s)
            got, want = tx.hit_angles(s), _hits_by_root_finding(tx, s)
            for g, w in zip(got, want, strict=True):
                assert (g is None) == (w is None), (s, got, want)
                if g is not None:
                    assert abs(g - w) < 1e-11, (s, got, want)
                    hits += 1
    assert hits > 1000
