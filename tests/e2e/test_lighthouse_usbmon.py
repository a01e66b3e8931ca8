"""Issue 31 items 3 and 4, the fixed contract, as a user runs it (separate processes):
`lvmd replay --usbmon CAPTURE --obs-out --site-out --no-publish` and `lvmd calibrate --usbmon
CAPTURE --site-out --report` on the shared captures (tests/data/lighthouse, MIT), against
libsurvive's decode of the same bytes and its base-station solution (`LH_POSE`)."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lvmd.geometry import rotation
from lvmd.siteload import load_site

DATA = Path(__file__).resolve().parents[1] / "data" / "lighthouse"
CAPTURES = {"lh2": ("lh2_test_cal.pcap.gz", "lh2_test_cal.ref.rec.gz", "B"),
            "lh1": ("index-lhv1.pcap.gz", "index-lhv1.ref.rec.gz", "A")}  # fmt: skip


def _lvmd(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lvmd.cli", *args], capture_output=True, text=True, timeout=timeout)


def _ref_lines(name: str, kind: str) -> list[list[str]]:
    with gzip.open(DATA / name, "rt", errors="replace") as f:
        return [p for p in (line.split() for line in f) if len(p) > 2 and p[2] == kind]


@pytest.mark.parametrize("case", sorted(CAPTURES))
def test_replay_usbmon_writes_observations_and_their_site(case, tmp_path):
    capture, ref_name, kind = CAPTURES[case]
    obs_out, site_out = tmp_path / "obs.jsonl", tmp_path / "site.toml"
    res = _lvmd("replay", "--usbmon", str(DATA / capture), "--obs-out", str(obs_out), "--site-out", str(site_out),
                "--no-publish")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "observation(s) from 2 station(s)" in res.stderr, res.stderr
    every = [json.loads(x) for x in obs_out.read_text().splitlines()]
    lines = [o for o in every if o["kind"] == "angles"]
    tilts = [o for o in every if o["kind"] == "tilt"]
    assert len(lines) > 5000 and len(tilts) > 1000 and len(lines) + len(tilts) == len(every)
    assert all(o["sensor"].endswith(":imu") and "lighthouse_imu" in o["raw"] for o in tilts)
    # every hit behind an observation is one of libsurvive's, with its angle (from its first one on)
    ref = {}
    for p in _ref_lines(ref_name, kind):
        if p[1] != "T20":
            continue
        key = (int(p[3]), int(p[4]), int(p[5]), int(p[6])) if kind == "B" else (int(p[8]), int(p[3]), int(p[5]), int(p[4]) & 1)
        ref[key] = float(p[7])
    first = min(k[2] for k in ref)  # libsurvive's first hit (LH1: it locks on 0.35 s after lvmd)
    site = load_site(site_out)
    d = []
    for o in lines:
        assert o["schema"] == "lvm.obs/1" and o["kind"] == "angles" and o["sensor"] in site.sensors
        lh = o["raw"]["lighthouse"]
        assert lh["gen"] == (2 if case == "lh2" else 1) and o["target"] == f"{lh['serial']}:{lh['sensor']}"
        assert [h["plane"] for h in lh["hits"]] == [0, 1]
        d += [abs(ref[(lh["channel"], lh["sensor"], h["timecode"], h["plane"])] - h["angle"])
              for h in lh["hits"] if h["timecode"] >= first]  # fmt: skip
        assert np.all(np.linalg.eigvalsh(np.array(o["cov"])) > 0)
    # libsurvive's angle to 1e-6, but for hits after missed LH2 syncs: there its rotor period is
    # off by up to a tick per missed revolution (test_lighthouse_decode.AFTER_SKIP), lvmd's is not
    d = np.array(d)
    assert np.mean(d > 1e-6) < 1e-3 and d.max() < 1e-6 + 10 * 6.6e-6
    stations = {k for k, v in site.sensors.items() if "lighthouse" in v.params}
    assert {o["sensor"] for o in lines} == stations and len(stations) == 2
    assert {o["sensor"] for o in tilts} == {b.tilt for b in site.bodies.values()}
    targets = {t for b in site.bodies.values() for t in b.targets}
    assert {o["target"] for o in lines} <= targets
    for s in (site.sensors[k] for k in stations):  # the OOTX calibration is the station's intrinsics
        assert len(s.params["lighthouse"]["cal"]) == 2 and s.params["lighthouse"]["sigma_plane_measured"]


def test_a_cut_capture_is_named_and_what_came_before_is_kept(tmp_path):
    whole = (DATA / "lh2_test_cal.pcap.gz").read_bytes()
    cut = tmp_path / "cut.pcap.gz"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    obs_out = tmp_path / "obs.jsonl"
    res = _lvmd("replay", "--usbmon", str(cut), "--obs-out", str(obs_out), "--no-publish")
    assert res.returncode == 2, res.stderr
    assert "cut.pcap.gz" in res.stderr and "record" in res.stderr and "Traceback" not in res.stderr
    assert len(obs_out.read_text().splitlines()) > 1000


def test_usage_errors_are_said():
    res = _lvmd("replay", "--usbmon", str(DATA / "missing.pcap"), "--no-publish", "--obs-out", "/tmp/x.jsonl")
    assert res.returncode == 2 and "missing.pcap" in res.stderr
    res = _lvmd("replay", "somedir", "--usbmon", str(DATA / CAPTURES["lh2"][0]))
    assert res.returncode == 2 and "not both" in res.stderr


def _lh_poses(ref_name: str) -> dict[int, np.ndarray]:
    out = {}
    with gzip.open(DATA / ref_name, "rt", errors="replace") as f:
        for line in f:
            p = line.split()
            if len(p) >= 10 and p[2] == "LH_POSE":
                out[int(p[1])] = np.array([float(v) for v in p[3:10]])
    return out


def _quat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("case", sorted(CAPTURES))
def test_calibrate_usbmon_agrees_with_libsurvives_base_stations(case, tmp_path):
    """The distance between the two base stations within 30 mm of libsurvive's, the rotation
    between them within 1° (the issue's goals; both are frame-free)."""
    capture, ref_name, _ = CAPTURES[case]
    site_out, report = tmp_path / "cal.toml", tmp_path / "report.json"
    res = _lvmd("calibrate", "--usbmon", str(DATA / capture), "--site-out", str(site_out), "--report", str(report))
    assert res.returncode in (0, 1), res.stderr
    assert "still interval(s)" in res.stderr and "data snooping" in res.stderr
    site = load_site(site_out)
    ours = {int(sid.split("-")[1]): s for sid, s in site.sensors.items() if "lighthouse" in s.params}
    assert any(s.kind == "tilt" for s in site.sensors.values()) and all(b.tilt for b in site.bodies.values())
    ref = _lh_poses(ref_name)
    assert set(ours) == set(ref)  # one-to-one with libsurvive's numbering
    a, b = sorted(ref)
    d_ours = np.linalg.norm(ours[a].position - ours[b].position)
    d_ref = np.linalg.norm(ref[a][:3] - ref[b][:3])
    assert abs(d_ours - d_ref) < 0.030, (d_ours, d_ref)
    rot_ours = _angle_deg(rotation(*ours[a].rotation_angles), rotation(*ours[b].rotation_angles))
    rot_ref = _angle_deg(_quat(ref[a][3:]), _quat(ref[b][3:]))
    assert abs(rot_ours - rot_ref) < 1.0, (rot_ours, rot_ref)
    # the datum is levelled by the tracker's accelerometer (its IMU is the body's inclinometer); each
    # base station's own "up" (OOTX) must then point up too. An error in either frame convention
    # shows as tens of degrees; the stations' own accelerometers disagree with each other by 1.2°
    # (LH2) and 2.9° (LH1) here, so 5° is the bound that tests the conventions (measured: 0.6°,
    # 1.6° on LH2; 1.7°, 2.7° on LH1)
    for s in ours.values():
        u = np.array(s.params["lighthouse"]["up"], float)
        g = rotation(*s.rotation_angles) @ (np.array([-u[2], -u[0], u[1]]) / np.linalg.norm(u))
        assert np.degrees(np.arccos(g[2])) < 5.0
    # libsurvive's frame is levelled by the stations' up vectors: the height difference agrees
    # within the distance goal plus what 1° of tilt moves over the baseline
    dz_ours, dz_ref = ours[a].position[2] - ours[b].position[2], ref[a][2] - ref[b][2]
    assert abs(dz_ours - dz_ref) < 0.030 + d_ref * np.sin(np.radians(1.0)), (dz_ours, dz_ref)
    rep = json.loads(report.read_text())
    assert rep["converged"] and set(rep["sensors"]) == {f"lh{2 if case == 'lh2' else 1}-{k}" for k in ref}
    print(f"{case}: distance {d_ours:.4f} m (libsurvive {d_ref:.4f}), rotation {rot_ours:.2f}° ({rot_ref:.2f}°)")
