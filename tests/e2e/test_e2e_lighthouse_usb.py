"""End to end (issue 31 items 2, 6): `lvmd sim --scenario lighthouse-usb` (a Vive Tracker served
over USB/IP, two Lighthouse 2 stations) and `lvmd run` as separate processes; the driver opens the
tracker with pyusb through drivers/usbip.py, reads its configuration, switches it to raw light
reports, and is unplugged once. The site knows the stations' poses but not their calibration: the
driver decodes it from the OOTX bits (each frame ≈ 9 s), and from then on the tracker's fused pose
puts its photodiodes where the truth has them, within their covariance."""

from __future__ import annotations

import time

import numpy as np

from lvmd.bus import Bus, client_settings
from lvmd.procs import stop_group
from tests.support.lighthouse import SiteListener, serve_uncalibrated, wait_calibrated, wait_points
from tests.support.procs import free_port, start_lvmd

UNPLUG_AT_S, UNPLUG_FOR_S = 5.0, 1.5
SERIAL = "LHR-5EA10001"
EPOCHS = 40


def test_tracker_over_usbip_end_to_end(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    site = tmp_path / "site.toml"
    unplug = f"tracker-1:{UNPLUG_AT_S}:{UNPLUG_FOR_S}"
    sim, doc = serve_uncalibrated("lighthouse-usb", site, endpoint, "--unplug", unplug)
    try:
        heard = SiteListener(Bus("tracker", client_settings(endpoint)))
        pts, truth, obs, diag, lock = heard.pts, heard.truth, heard.obs, heard.diag, heard.lock
        run = start_lvmd("run", "--site", str(site))
        t_run = time.monotonic()
        t_cal = wait_calibrated(obs, lock, {"lh2-0", "lh2-4"}, t_run + 60)
        if t_cal is not None:  # then 40 epochs' points (2 s unloaded; a loaded machine fuses later)
            wait_points(pts, lock, t_cal + 1.0, EPOCHS, time.monotonic() + 40)
        heard.close()
        out = (stop_group(run, 10), run.stdout.read())[1]
    finally:
        stop_group(sim, 10)
    assert t_cal is not None, out[-2000:]
    # unplugged once: lost, then opened again through pyusb (the driver's retry)
    assert "device lost" in out and out.count("connected on usbip://") >= 2, out[-2000:]
    assert any(d.get("event") == "unplugged" for d in diag) and any(d.get("event") == "replugged" for d in diag)
    angles = [(t, o) for t, o in obs if o.kind == "angles"]
    assert len(angles) > 2000 and all(o.raw["lighthouse"]["gen"] == 2 for _, o in angles)
    assert {o.raw["lighthouse"]["serial"] for _, o in angles} == {SERIAL}
    early = [o for t, o in angles if t < t_run + 3.0]
    late = [o for t, o in angles if t > t_cal + 0.5]
    assert early and all("uncalibrated-station" in o.flags for o in early)
    assert len(late) > 1000 and not any("uncalibrated-station" in o.flags for o in late), out[-2000:]
    R = _body_rotation(doc, truth)
    _check_tilt([o for t, o in obs if o.kind == "tilt" and t > t_run + 3.0], R, doc)
    good = [p for t, p in pts if t > t_cal + 1.0 and p["x"] is not None and p["verdict"] == "accepted"
            and p["target"] in truth]  # fmt: skip
    epochs = {p["t_ns"] for p in good}
    assert len(epochs) >= EPOCHS, (len(good), len(pts), out[-1500:])
    d2 = {}
    for p in good:
        e = np.array(p["x"]) - truth[p["target"]]
        d2.setdefault(p["t_ns"], []).append(e @ np.linalg.solve(np.array(p["cov"]), e))
    per_epoch = [np.mean(v) for v in d2.values()]
    err = np.median([np.linalg.norm(np.array(p["x"]) - truth[p["target"]]) for p in good])
    print(f"tracker: {len(good)} accepted points in {len(epochs)} epochs after the OOTX, mean d² = "
          f"{np.mean(per_epoch):.2f}, median |x − truth| = {err * 1e3:.3f} mm")
    # one body pose per epoch: its targets' d² move together, so the epochs are the samples; a
    # χ²(3) has variance 6, the mean of an epoch's d² at most that
    assert abs(np.mean(per_epoch) - 3) < 3 * np.sqrt(6 / len(epochs))


def _body_rotation(doc: dict, truth: dict) -> np.ndarray:
    """The tracker's rotation in the world from the truth of its photodiodes (Kabsch)."""
    body = doc["body"][0]["targets"]
    keys = [k for k in body if k in truth]
    P, Q = np.array([body[k] for k in keys]), np.array([truth[k] for k in keys])
    H = (P - P.mean(0)).T @ (Q - Q.mean(0))
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


def _check_tilt(tilts: list, R_body: np.ndarray, doc: dict) -> None:
    """The IMU's (roll, pitch) as the truth has them: "up" in the IMU frame, whose axes in the body
    frame the site's tilt_rotation gives (DESIGN.md's inclinometer convention)."""
    from lvmd.geometry import rotation

    assert len(tilts) > 20
    R_imu = rotation(*doc["body"][0]["tilt_rotation"])
    u = (R_body @ R_imu).T @ np.array([0.0, 0.0, 1.0])
    expect = np.array([np.arctan2(u[1], u[2]), np.arctan2(-u[0], np.hypot(u[1], u[2]))])
    got = np.array([[o.values["roll"], o.values["pitch"]] for o in tilts])
    sig = np.sqrt(np.array([np.diag(o.cov) for o in tilts]))
    z = (got - expect) / sig
    print(f"tilt: expected {np.degrees(expect).round(3)}°, mean {np.degrees(got.mean(0)).round(3)}°, "
          f"mean z {z.mean(0).round(2)}, std z {z.std(0).round(2)}")
    assert np.all(np.abs(z.mean(0)) < 3 / np.sqrt(len(tilts)) + 0.5)  # the accelerometer's bias: < 0.5 σ
    assert np.all(z.std(0) < 1.5)


def _d2_per_epoch(pts: list, truth: dict, after: float) -> tuple[list[float], list[dict]]:
    good = [p for t, p in pts if t > after and p["x"] is not None and p["verdict"] == "accepted"
            and p["target"] in truth]  # fmt: skip
    d2: dict[int, list[float]] = {}
    for p in good:
        e = np.array(p["x"]) - truth[p["target"]]
        d2.setdefault(p["t_ns"], []).append(float(e @ np.linalg.solve(np.array(p["cov"]), e)))
    return [float(np.mean(v)) for v in d2.values()], good


def test_tracker_behind_a_watchman_dongle_end_to_end(tmp_path):
    """The same tracker paired to a Watchman dongle (`lighthouse-radio`): the driver sends the
    radio's set-up, reads its raw-mode-0 pulses, switches it to raw mode 1 and fuses the radio's
    packets; unplugged once. The site has the stations' calibration: no OOTX wait."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    site = tmp_path / "site.toml"
    sim = start_lvmd("sim", "--scenario", "lighthouse-radio", "--site-out", str(site), "--zenoh", endpoint,
                     "--unplug", "tracker-1:3.0:1.0")  # fmt: skip
    try:
        t_end = time.time() + 20
        while not site.exists():
            assert sim.poll() is None and time.time() < t_end
            time.sleep(0.05)
        heard = SiteListener(Bus("tracker", client_settings(endpoint)))
        run = start_lvmd("run", "--site", str(site))
        t_run = time.monotonic()
        wait_points(heard.pts, heard.lock, t_run + 5.0, EPOCHS, time.monotonic() + 40)
        heard.close()
        out = (stop_group(run, 10), run.stdout.read())[1]
    finally:
        stop_group(sim, 10)
    assert "device lost" in out and out.count("connected on usbip://") >= 2, out[-2000:]
    events = [d.get("event") for d in heard.diag]
    assert "replugged" in events and "radio_raw_mode_1" in events[events.index("replugged") :], events
    angles = [o for _, o in heard.obs if o.kind == "angles"]
    assert len(angles) > 1000 and {o.raw["lighthouse"]["serial"] for o in angles} == {SERIAL}
    per_epoch, good = _d2_per_epoch(heard.pts, heard.truth, t_run + 5.0)
    assert len(per_epoch) >= EPOCHS, (len(good), out[-1500:])
    err = np.median([np.linalg.norm(np.array(p["x"]) - heard.truth[p["target"]]) for p in good])
    print(f"radio: {len(good)} accepted points in {len(per_epoch)} epochs, mean d² = {np.mean(per_epoch):.2f}, "
          f"median |x − truth| = {err * 1e3:.3f} mm")
    assert abs(np.mean(per_epoch) - 3) < 3 * np.sqrt(6 / len(per_epoch))
