"""Observations of known reference positions with known σ, for the σ̂ estimate (lvmd sigma)."""

from __future__ import annotations

import json

import numpy as np

from lvmd.geometry import cartesian_to_spherical, rotation, to_local
from lvmd.model import Observation

SITE = {"site": {"name": "lab"},
        "sensor": [{"id": "us-1", "kind": "distance", "position": [0.0, 0.0, 3.0], "sigma": {"d": 0.01}},
                   {"id": "cam-1", "kind": "angles", "position": [5.0, 0.0, 1.0], "rotation": [0.0, 0.0, 2.5],
                    "sigma": {"theta": 1e-3, "phi": 1e-3}}]}


TRUE = {"us-1": {"d": 0.003}, "cam-1": {"theta": 2e-4, "phi": 3e-4}}


def sigma_data(rng, m=2000, noise=lambda rng, s, n: rng.normal(0, s, n)):
    X = rng.uniform([0, 0, 0], [4, 4, 2], (m, 3))
    refs, obs = [], []
    for k, x in enumerate(X):
        t = 1_800_000_000_000_000_000 + k * 10_000_000
        refs.append(json.dumps({"schema": "lvm.point/1", "target": "A", "t_ns": t, "x": list(x)}))
        d = np.linalg.norm(x - [0, 0, 3.0])
        obs.append(Observation("lab", "us-1", "A", t + 300_000, k, "distance",
                               {"d": d + noise(rng, TRUE["us-1"]["d"], 1)[0]}, np.array([[1e-4]]), {}).to_json())
        _, th, ph = cartesian_to_spherical(to_local(rotation(0, 0, 2.5), np.array([5.0, 0, 1]), x))
        obs.append(Observation("lab", "cam-1", "A", t - 200_000, k, "angles",
                               {"theta": float(th) + noise(rng, 2e-4, 1)[0], "phi": float(ph) + noise(rng, 3e-4, 1)[0]},
                               np.eye(2) * 1e-6, {}).to_json())
    return "\n".join(obs) + "\n", "\n".join(refs) + "\n"
