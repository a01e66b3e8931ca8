"""End to end (issue 31 items 5, 6): `lvmd sim --scenario lighthouse-deck` (a Bitcraze deck on a
pty, two Lighthouse 2 stations) and `lvmd run` as separate processes. The site knows the
stations' poses; the test takes their factory calibration out of it, so the driver must decode it
from the OOTX bits (a frame is ≈ 443 revolutions, 8.7 s; joining mid-frame, the driver has one
within 17.4 s). From then on the photodiodes' triangulated points agree with the truth within
their covariance; the observations before it are flagged `uncalibrated-station`."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from lvmd.bus import Bus, client_settings
from lvmd.procs import stop_group
from tests.support.lighthouse import SiteListener, serve_uncalibrated, wait_calibrated
from tests.support.procs import free_port, start_lvmd

pytestmark = pytest.mark.e2e


def test_deck_end_to_end(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    site = tmp_path / "site.toml"
    sim, _ = serve_uncalibrated("lighthouse-deck", site, endpoint, "--clean", "--dir", str(tmp_path))
    try:
        heard = SiteListener(Bus("deck", client_settings(endpoint)))
        pts, truth, obs, lock = heard.pts, heard.truth, heard.obs, heard.lock
        run = start_lvmd("run", "--site", str(site))
        t_run = time.monotonic()
        # each station's OOTX frame is 443 bits at one a revolution (≈ 9 s), so its calibration
        # comes 9–18 s after the driver starts, later on a loaded machine: wait for both, then 5 s more
        t_cal = wait_calibrated(obs, lock, {"lh2-0", "lh2-4"}, t_run + 60)
        time.sleep(5.0)
        heard.close()
        out = (stop_group(run, 10), run.stdout.read())[1]
    finally:
        stop_group(sim, 10)
    assert t_cal is not None, out[-2000:]
    assert len(obs) > 1000, out[-2000:]
    assert all(o.kind == "angles" and o.raw["lighthouse"]["gen"] == 2 for _, o in obs)
    early = [o for t, o in obs if t < t_run + 4.0]
    late = [o for t, o in obs if t > t_cal + 0.5]
    assert early and all("uncalibrated-station" in o.flags for o in early)
    assert len(late) > 300 and not any("uncalibrated-station" in o.flags for o in late), out[-2000:]
    good = [p for t, p in pts if t > t_cal + 1.0 and p["x"] is not None and p["verdict"] == "accepted"]
    from collections import Counter

    (tmp_path.parent / "deck_points.json").write_text(json.dumps([p for _, p in pts][-20:]))

    assert len(good) > 50, (Counter((p["verdict"], p["x"] is None) for _, p in pts), json.dumps(pts[-1][1])[-2500:] if pts else None)
    d2 = [(np.array(p["x"]) - truth[p["target"]]) @ np.linalg.solve(np.array(p["cov"]), np.array(p["x"]) - truth[p["target"]])
          for p in good]  # fmt: skip
    print(f"deck: {len(good)} accepted points after the OOTX, mean d² = {np.mean(d2):.2f}")
    # χ²(3) has mean 3, and the mean of n independent ones σ √(6/n); but the deck's count errs with
    # variance f(1 − f), f the count's phase, fixed per photodiode and plane for a still deck (the
    # driver's σ takes its mean, 1/6): over these 16 phases that mean itself varies by
    # 6·std(f(1 − f))/√16 = 11 %, so the bound is 3σ of both
    spread = np.hypot(np.sqrt(6 / len(good)), 3 * 6 * np.sqrt(1 / 30 - 1 / 36) / 4)
    assert abs(np.mean(d2) - 3) < 3 * spread
