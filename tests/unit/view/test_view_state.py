"""lvmd view's model (issue 14): the scene of a site, ellipsoids, the page's summary of a point,
decimation of the point stream and the device states, without a bus or a browser."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lvmd.siteload import load_site
from lvmd.view.scene import devices_of_sensor, ellipsoid_axes, field_of_view, point_summary, scene_of
from lvmd.view.state import DATA_STALE_S, STATUS_STALE_S, ViewState, device_state
from tests.support import GOLDEN

WORKSHOP = GOLDEN / "workshop" / "site.toml"


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def point(target="A", verdict="accepted", x=(1.0, 2.0, 0.5), cov=None, checks=()):
    cov = np.diag([1e-6, 4e-6, 9e-6]).tolist() if cov is None else cov
    return {"schema": "lvm.point/1", "site": "s", "target": target, "t_ns": 5, "x": list(x), "cov": cov,
            "method": "cooperative", "sensors": ["a", "b"], "n_obs": 4, "dof": 1, "chi2": 0.5, "s0": 0.7,
            "verdict": verdict, "checks": list(checks)}


def test_ellipsoid_axes_rebuild_the_covariance():
    rng = np.random.default_rng(3)
    for _ in range(50):
        a = rng.normal(size=(3, 3))
        cov = a @ a.T * 1e-6
        axes = np.array(ellipsoid_axes(cov))
        assert np.allclose(axes.T @ axes, cov, rtol=1e-9, atol=1e-18)  # Σ = Σᵢ aᵢ aᵢᵀ
        lengths = np.linalg.norm(axes, axis=1)
        assert np.all(np.diff(lengths) <= 1e-15)  # largest first
    assert ellipsoid_axes(np.diag([1.0, 1.0, -1.0])) is None  # not a covariance
    assert ellipsoid_axes(np.full((3, 3), np.nan)) is None


def test_point_summary_in_mm_with_U_and_failed_checks():
    checks = [
        {"name": "energy", "statistic": 30.5, "threshold": 11.3, "passed": False, "detail": ""},
        {"name": "sigma", "statistic": 3.0, "threshold": 1.7, "passed": False, "detail": "warning only"},
        {"name": "observability", "statistic": 4, "threshold": 3, "passed": True, "detail": ""},
    ]
    s = point_summary(point(verdict="rejected", checks=checks))
    assert s["x_mm"] == [1000.0, 2000.0, 500.0]
    assert s["U_mm"] == pytest.approx(2000 * math.sqrt(14e-6))  # book eq. 8.90
    assert [(c["name"], c["warning"]) for c in s["failed"]] == [("energy", False), ("sigma", True)]
    empty = point_summary({**point(), "x": None, "cov": None})
    assert empty["x"] is None and empty["U_mm"] is None and empty["axes"] is None


def test_scene_of_the_workshop_draws_every_sensor_with_a_pose():
    site = load_site(WORKSHOP)
    scene = scene_of(site)
    drawn = {s["id"] for s in scene["sensors"]}
    assert drawn == {s.id for s in site.sensors.values() if s.kind != "tilt"}  # inclinometers ride on the probe
    assert scene["tips"] == ["V"] and {"A", "B", "V"} - set(scene["targets"]) == {"V"}
    cam = next(s for s in site.sensors.values() if "camera" in s.params)
    f = field_of_view(cam)
    lens = cam.params["camera"]
    assert f["type"] == "frustum"
    assert f["tan"][1] == pytest.approx((lens["size"][0] - lens["c"][0]) / lens["f"][0])
    us = next(s for s in site.sensors.values() if "ultrasound" in s.params)
    assert field_of_view(us) == {"type": "cone", "half_deg": 80.0, "range_m": 6.0}  # the Cricket cone
    assert set(devices_of_sensor(site, us.id)) == {"cricket-A", "cricket-B"}  # each listener hears it
    dev = next(d for d in site.devices.values() if "sensor" in d.options)
    assert devices_of_sensor(site, dev.options["sensor"]) == [dev.id]
    mscms1 = load_site(GOLDEN / "mscms1" / "site.toml")  # beacons that name no driver: heard by the listeners
    assert {tuple(s["devices"]) for s in scene_of(mscms1)["sensors"]} == {("cricket-A", "cricket-B")}
    for s in scene["sensors"]:  # the axes are a rotation's columns
        R = np.array(s["axes"]).T
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_points_are_decimated_per_frame_and_every_rejection_is_counted():
    clock = Clock()
    st = ViewState("s", clock=clock)
    st.frame()
    for i in range(1000):  # a 1 kHz tracker between two frames
        st.on_points([point(x=(i * 1e-3, 0.0, 0.0), verdict="rejected" if i % 100 == 0 else "accepted")])
    clock.t += 1 / 30
    f = st.frame()
    assert list(f["points"]) == ["A"] and f["points"]["A"]["x"][0] == pytest.approx(0.999)
    assert f["counters"]["points"] == 1000 and f["counters"]["rejected"] == 10
    lines = [d for d in f["diag"] if d["scope"] == "point/A"]
    assert len(lines) == 1 and lines[0]["text"].startswith("10 rejected")  # one line, the count
    clock.t += 1 / 30
    f2 = st.frame()
    assert f2["points"] == {} and "diag" not in f2  # nothing new: nothing sent
    assert len(st.snapshot()["trails"]["A"]) == 1  # one trail position per TRAIL_PERIOD_S
    st.on_points([{**point(verdict="degraded"), "excluded": {"sensor": "us-03", "why": "energy"}}])
    clock.t += 1.0  # a degraded one (exclude-and-resolve): a warning line with what was left out
    f = st.frame()
    degraded = [d for d in f["diag"] if d["scope"] == "point/A"]
    assert len(degraded) == 1 and degraded[0]["level"] == "warn"
    assert degraded[0]["text"].startswith("1 degraded epoch(s); newest: excluded") and "us-03" in degraded[0]["text"]
    assert f["counters"]["degraded"] == 1


def test_a_snapshot_does_not_take_updates_from_the_frames():
    clock = Clock()
    st = ViewState("s", clock=clock)
    st.on_points([point(target="A", verdict="rejected")])
    clock.t += 1.5
    snap = st.snapshot()  # a page connecting, or /api/state, between two frames
    assert "A" in snap["points"]
    f = st.frame()
    assert "A" in f["points"] and "A" in f["trail"]  # the pages already connected still get it
    n = [d["n"] for d in snap["diag"]]
    assert n and [d["n"] for d in f["diag"]] == n  # the same lines, numbered: a page skips them


def test_device_states_connected_stale_lost():
    clock = Clock()
    st = ViewState("s", clock=clock)
    st.on_status({"device": "lt-1", "driver": "emscon", "connected": True, "rate_hz": 1000.0, "last_obs_age_s": 0.001})

    def state():
        return {r["id"]: r["state"] for r in st.snapshot()["devices"]}["lt-1"]

    assert state() == "connected"
    clock.t += DATA_STALE_S + 0.1  # statuses go on, observations stopped
    st.on_status({"device": "lt-1", "connected": True, "last_obs_age_s": DATA_STALE_S + 0.1})
    assert state() == "stale"
    st.on_status({"device": "lt-1", "connected": True, "last_obs_age_s": 0.002})
    assert state() == "connected"
    clock.t += STATUS_STALE_S + 0.1  # nothing at all: the node went
    assert state() == "stale"
    st.on_status({"device": "lt-1", "connected": True, "last_obs_age_s": 0.0})
    st.on_diag("device/lt-1", {"event": "disconnected", "site": "s", "reason": "EOF"})
    assert state() == "lost"  # at once, not at the next status
    assert any("disconnected" in d["text"] for d in st.snapshot()["diag"])
    st.on_status({"device": "lt-1", "connected": True, "last_obs_age_s": 0.0})
    assert state() == "connected"
    st.on_alive("lt-1", False)
    assert state() == "lost"
    assert device_state({"status_at": None, "alive": None}, 0.0) == "unknown"


def test_snapshot_says_why_the_scene_is_empty():
    st = ViewState("s")
    snap = st.snapshot()
    assert snap["scene"] is None and "waiting" in snap["waiting"]
    st.set_site(load_site(WORKSHOP))
    snap = st.snapshot()
    assert snap["waiting"] == "" and len(snap["scene"]["sensors"]) == 34
    assert {r["id"] for r in snap["devices"]} == set(load_site(WORKSHOP).devices)
    assert all(r["state"] == "unknown" for r in snap["devices"])  # in the site, not heard of yet
