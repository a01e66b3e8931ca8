"""Book §5.7 and ch. 2, the rotary-laser (iGPS / R-LAT) network: the transmitters' intrinsics are
the factory's and held (the driver turns pulse times into azimuth and elevation with them), so
the network calibration is a bundle of every transmitter's 6 extrinsics and every bar pose, from
angles only, in a free datum whose scale comes from calibrated bars at ≥ 8 positions and
orientations (digest 4(b) 6, 4(d) 10). A 202 mm photodiode pair as the scale bar; a second 202 mm
pair whose length is not given (its targets' prior is 10 mm: 10³ × the σ the data give it, so it pulls by ~10⁻⁶ of that; a vaguer one leaves the bar's own frame to crawl) is the test length: recovered within
its propagated σ; a 1.5 m bar at 8 more poses shrinks that σ more than a second 202 mm bar at 8
more poses does (ch. 2: longer bars give better scale). Measured (seed 17): σ 27.2 µm with the
202 mm bar, 23.3 µm with a second one, 18.8 µm with the 1.5 m bar; errors 4.5, 0.7, 10.5 µm."""

from __future__ import annotations

import numpy as np

from lvmd.calibration.network import Network
from lvmd.calibration.plan import parse_plan
from lvmd.geometry import cartesian_to_spherical, rotation, to_local
from lvmd.model import Observation
from lvmd.site import parse_site

T0 = 1_900_000_000_000_000_000
SIGMA_A = 2e-5  # rad: ≈ 0.1 mm at 5 m (book Table 2.2's σ ≈ 0.1–0.2 mm)
FAN_HALF_RAD = np.radians(40.0)  # the fans' vertical extent (sims/rlat.py)
TX = [((-1.0, -1.0, 2.2), 0.4), ((9.0, -0.5, 1.6), 2.1), ((8.5, 7.0, 2.4), -2.5), ((-0.5, 6.5, 1.4), -0.9)]


def _bar_poses(rng, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """n poses of a bar (its axis the body z) over the floor at 0.6–1.8 m, tilted 11–57° every way
    (not near φ = ±90°, where ω and κ of R = Rx Ry Rz become one)."""
    out = []
    for _ in range(n):
        axis_tilt, az = rng.uniform(0.2, 1.0), rng.uniform(-np.pi, np.pi)
        out.append((np.array([rng.uniform(2, 7), rng.uniform(1.5, 5.5), rng.uniform(0.6, 1.8)]),
                    np.array([axis_tilt * np.cos(az), axis_tilt * np.sin(az), 0.0])))
    return out


def _session(rng, bars: dict[str, tuple[float, float, int]]):
    """bars: id → (length, σ of its targets' coordinates, stations). Site with drawing poses."""
    sensors = [(f"tx-{k + 1}", np.array(p), np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), kappa]))
               for k, (p, kappa) in enumerate(TX)]
    site = parse_site({"site": {"name": "igps"}, "sensor": [
        {"id": sid, "kind": "angles", "position": [float(v) for v in pos + rng.uniform(-0.05, 0.05, 3)],
         "rotation": [float(v) for v in ang + rng.uniform(-0.035, 0.035, 3)],
         "sigma": {"theta": SIGMA_A, "phi": SIGMA_A}} for sid, pos, ang in sensors]}, "igps.toml")
    bodies, stations, obs = [], [], []
    k = 0
    for bid, (length, sigma, n) in bars.items():
        targets = {"P": np.zeros(3), "Q": np.array([0.0, 0.0, length])}
        bodies.append({"id": bid, "targets": {t: list(v) for t, v in targets.items()}, "sigma": sigma})
        for X, ang in _bar_poses(rng, n):
            R = rotation(*ang)
            t0 = T0 + 2 * k * 10**9
            stations.append({"id": f"s{k + 1}", "body": bid, "t_start_ns": t0, "t_end_ns": t0 + 10**9})
            for label, p in targets.items():
                Y = R @ p + X
                for sid, pos, a in sensors:
                    _, th, ph = (float(v) for v in cartesian_to_spherical(to_local(rotation(*a), pos, Y)))
                    if abs(ph) > FAN_HALF_RAD:
                        continue
                    for j in range(3):
                        e = rng.normal(0, SIGMA_A, 2)
                        obs.append(Observation("igps", sid, label, t0 + (j + 1) * 2 * 10**8, 0, "angles",
                                               {"theta": th + e[0], "phi": ph + e[1]}, np.eye(2) * SIGMA_A**2, {}))
            k += 1
    plan = parse_plan({"calibration": {"method": "network", "datum": "free", "estimate": ["tx-*"],
                                       "body": bodies, "station": stations}}, "plan.toml")
    return Network(site, plan, obs)


def _test_length(net, sol) -> tuple[float, float]:
    """The test bar's fitted length and its propagated σ (its two estimated targets)."""
    cp, cq = net.layout.target_col[("test", "P")], net.layout.target_col[("test", "Q")]
    v = sol.x[cq : cq + 3] - sol.x[cp : cp + 3]
    u = v / np.linalg.norm(v)
    J = np.zeros(len(sol.x))
    J[cp : cp + 3], J[cq : cq + 3] = -u, u
    return float(np.linalg.norm(v)), float(np.sqrt(J @ sol.Q @ J))


def test_a_202_mm_bar_scales_the_bundle_and_a_longer_bar_scales_it_better():
    got = {}
    for name, bars in (
        ("202 mm", {"scale": (0.202, 5e-6, 8), "test": (0.202, 0.01, 8)}),
        ("+0.202 m", {"scale": (0.202, 5e-6, 8), "more": (0.202, 5e-6, 8), "test": (0.202, 0.01, 8)}),
        ("+1.5 m", {"scale": (0.202, 5e-6, 8), "long": (1.5, 5e-6, 8), "test": (0.202, 0.01, 8)}),
    ):
        net = _session(np.random.default_rng(17), bars)
        sol = net.solve()
        assert sol.converged and 0.85 < sol.s0 < 1.15, (name, sol.s0)
        assert sol.datum_defect == 6  # translation and rotation: angles and bars fix only the scale
        length, sigma = _test_length(net, sol)
        assert abs(length - 0.202) < 3.29 * sigma, (name, length, sigma)
        got[name] = sigma
    # 8 more poses of a bar help either way; of a 1.5 m bar more than of a second 202 mm one: the scale
    assert got["+1.5 m"] < got["+0.202 m"] < got["202 mm"], got
