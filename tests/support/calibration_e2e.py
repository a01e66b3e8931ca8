"""What the calibration user-story tests share: `lvmd sim` of a calibration scenario, `lvmd
calibrate --live` against it, and the judging of tips held still against the truth."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time

import numpy as np

from lvmd.procs import free_port, stop_group
from tests.support.procs import start_lvmd


def wait_for(path, proc, seconds=20.0) -> None:
    """Until `path` exists; an AssertionError with the process' output if it dies or times out."""
    t_end = time.monotonic() + seconds
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > t_end:
            raise AssertionError(f"{path.name} never appeared: {proc.stdout.read() if proc.stdout else ''}")
        time.sleep(0.1)


#: At most this many live calibration sessions at once across pytest-xdist's workers: a session is
#: a simulator and `lvmd calibrate --live` in real time, and on two cores three or four at once
#: starved their acquisition (issue 31's session: MScMS-I's us-02 converged 0.58 m off, the
#: workshop's s0 rose to 12.9; each alone, or any two, passed).
LIVE_SLOTS = 2
#: How long after its capture `lvmd calibrate --live` may take to solve and write before the test
#: gives up on it. Under this session's CI load the workshop's session did not end within 300 s
#: either (issue 31's note): longer is not the remedy, so it stays at 140 s.
SOLVE_MARGIN_S = 140.0


@contextlib.contextmanager
def live_slot():
    """One of LIVE_SLOTS lock files in the temporary directory, held while the session runs."""
    import fcntl
    import tempfile

    while True:
        for k in range(LIVE_SLOTS):
            f = open(os.path.join(tempfile.gettempdir(), f"lvmd-live-calibration-{os.getuid()}-{k}.lock"), "w")  # noqa: SIM115
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.close()
                continue
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)
                f.close()
            return
        time.sleep(0.5)


def sim_and_calibrate(tmp_path, scenario: str, sim_args=(), calibrate_args=(), duration_s=100.0, then=None):
    """Serve `scenario` (its site, plan and truth in tmp_path), run `lvmd calibrate --live` on it
    (cal.toml, r.json), call `then(ep)` while the simulator still runs, stop it; returns
    (the calibrate CompletedProcess, what `then` returned). Waits for a LIVE_SLOTS slot first."""
    with live_slot():
        return _sim_and_calibrate(tmp_path, scenario, sim_args, calibrate_args, duration_s, then)


def _sim_and_calibrate(tmp_path, scenario, sim_args, calibrate_args, duration_s, then):
    ep = f"tcp/127.0.0.1:{free_port()}"
    site, plan, truth = tmp_path / "site.toml", tmp_path / "plan.toml", tmp_path / "truth.toml"
    sim = start_lvmd("sim", "--scenario", scenario, *sim_args, "--site-out", str(site), "--plan-out", str(plan),
                     "--truth-out", str(truth), "--dir", str(tmp_path / "dev"), "--zenoh", ep)
    after = None
    try:
        wait_for(plan, sim, seconds=40.0)
        cal = subprocess.run([sys.executable, "-m", "lvmd.cli", "calibrate", "--site", str(site), "--plan", str(plan),
                              "--live", *calibrate_args, "--site-out", str(tmp_path / "cal.toml"),
                              "--report", str(tmp_path / "r.json"), "--duration", str(duration_s)],
                             capture_output=True, text=True, timeout=duration_s + SOLVE_MARGIN_S)
        if then is not None and cal.returncode == 0:
            after = then(ep)
    finally:
        stop_group(sim)
    return cal, after


def run_accepts(site) -> subprocess.CompletedProcess:
    """`lvmd run --role fuse` on `site` for a second (the site loads and the daemon starts)."""
    return subprocess.run([sys.executable, "-m", "lvmd.cli", "run", "--site", str(site), "--role", "fuse", "--listen",
                           f"tcp/127.0.0.1:{free_port()}", "--duration", "1"], capture_output=True, text=True, timeout=60)


def still_tip_nees(tips, truth_v) -> list[float]:
    """NEES of the accepted tips whose epoch saw the probe still (truth within ±0.5 s unmoving)."""
    tt = np.array([t for t, _, _ in truth_v])
    d2 = []
    for p in tips:
        if p.x is None or p.verdict != "accepted":
            continue
        near = [(x, m) for t, x, m in truth_v if abs(t - p.t_ns) < 0.5e9]
        if not near or any(m for _, m in near) or np.ptp([x for x, _ in near], axis=0).max() > 1e-9:
            continue
        e = p.x - truth_v[int(np.argmin(np.abs(tt - p.t_ns)))][1]
        d2.append(float(e @ np.linalg.solve(p.cov, e)))
    return d2
