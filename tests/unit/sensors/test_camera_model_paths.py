"""The camera model's two paths (lvmd.sensors.camera): plain floats for one report's few blobs,
numpy arrays for more, the same numbers."""

from __future__ import annotations

import numpy as np
import pytest

from lvmd.sensors.camera import SCALAR_MAX, CameraModel


@pytest.mark.parametrize("seed", range(40))
def test_the_scalar_path_equals_the_array_path(seed):
    rng = np.random.default_rng(seed)
    k = tuple(rng.uniform(-0.1, 0.1, 5) * [1, 0.3, 0.01, 0.01, 0.1]) if seed % 4 else (0.0,) * 5
    m = CameraModel(f=tuple(rng.uniform(800, 1500, 2)), c=tuple(rng.uniform([400, 300], [600, 450])),
                    skew=float(rng.uniform(-1, 1)), k=k)
    uv = rng.uniform([0, 0], [1024, 768], (int(rng.integers(1, SCALAR_MAX + 1)), 2))
    a = rng.uniform(0.1, 0.5)
    cov = np.array([[a, 0.05], [0.05, 0.4]])
    ang, c = m.pixels_to_angles(uv, cov)                       # the scalar path
    ang_a, c_a = m.pixels_to_angles(uv[None], cov)             # (1, n, 2): the array path
    assert np.allclose(ang, ang_a[0], rtol=0, atol=1e-12)
    assert np.allclose(c, c_a[0], rtol=1e-9, atol=0)
    assert ang.shape == (len(uv), 2) and c.shape == (len(uv), 2, 2)


@pytest.mark.parametrize("seed", range(40))
def test_the_rotary_laser_scalar_path_equals_the_array_path(seed):
    """lvmd.sensors.rlat: one revolution in plain floats against the same on arrays of one."""
    from lvmd.sensors.rlat import Transmitter

    rng = np.random.default_rng(seed)
    tx = Transmitter(float(rng.uniform(30, 60)), tuple(np.radians(rng.uniform([20, -40], [40, -20]))),
                     (0.0, float(rng.uniform(1.0, 2.0))), float(np.radians(30)) if seed % 3 == 0 else None)
    ts = float(rng.uniform(0, 1))
    t1, t2 = ts + np.sort(rng.uniform(0, 1 / tx.rev_hz, 2))
    one = tx.angles(ts, t1, t2, sigma_t=1e-7, sigma_strobe=2e-7 if seed % 2 else None)     # scalar path
    arr = tx.angles(np.array([ts]), np.array([t1]), np.array([t2]), sigma_t=1e-7,
                    sigma_strobe=2e-7 if seed % 2 else None)                               # array path
    assert bool(one[2]) == bool(arr[2][0])
    assert np.allclose(one[0], arr[0][0], rtol=0, atol=1e-12)
    assert np.allclose(one[1], arr[1][0], rtol=1e-9, atol=1e-30)


@pytest.mark.parametrize("seed", range(20))
def test_project_point_equals_the_array_path(seed):
    rng = np.random.default_rng(100 + seed)
    m = CameraModel(f=tuple(rng.uniform(800, 1500, 2)), c=tuple(rng.uniform([400, 300], [600, 450])),
                    skew=float(rng.uniform(-1, 1)), k=tuple(rng.uniform(-0.1, 0.1, 5) * [1, 0.3, 0.01, 0.01, 0.1]))
    n = int(rng.integers(1, SCALAR_MAX + 1))
    X = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(1, 5, n)])
    assert np.allclose(m.project(X), m.project(X[None])[0], rtol=0, atol=1e-9)  # pixels
    uv = m.project(X)
    back, _ = m.pixels_to_angles(uv)                        # and the inverse gets the direction back
    x, y = X[:, 0] / X[:, 2], X[:, 1] / X[:, 2]
    assert np.allclose(back[:, 0], np.arctan2(y, x), atol=1e-9)
