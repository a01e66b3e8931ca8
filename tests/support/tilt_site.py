"""A site with a CiA 410 inclinometer and an MM7.10 on one CAN bus (transport set by the test)."""

from __future__ import annotations

import math

SITE = {"site": {"name": "tilt"},
        "sensor": [{"id": "incl-1", "kind": "tilt", "position": [0, 0, 0],
                    "inclinometer": {"sigma_rad": math.radians(0.01)}},
                   {"id": "imu-1", "kind": "tilt", "position": [0, 0, 0], "imu": {"sigma_g": 0.002}}],
        "device": [{"id": "cia", "driver": "cia410", "transport": "virtual://x", "sensor": "incl-1", "node_id": 16},
                   {"id": "mm7", "driver": "mm7", "transport": "virtual://x", "sensor": "imu-1"}]}
