"""Regenerate the golden recordings of tests/data/golden/: for each scenario, `lvmd sim` serves
the simulated devices, `lvmd record` records them for a few seconds, and `lvmd replay` writes the
expected lvm.point/1 output. Run it only when a driver or the fusion changes on purpose, and say
why in the commit: tests/test_golden.py diffs every replay against these files.

    .venv/bin/python scripts/make_golden.py [--only mscms1,workshop]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from lvmd.procs import free_port  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "data" / "golden"
#: scenario → seconds recorded; together they exercise every driver
SCENARIOS = {"mscms1": 5.0, "workshop": 4.0}



def lvmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "lvmd.cli", *args]


def make(name: str, seconds: float) -> None:
    work = Path(tempfile.mkdtemp(prefix=f"golden-{name}-"))
    site = work / "site.toml"
    sim = subprocess.Popen(lvmd("sim", "--scenario", name, "--site-out", str(site), "--dir", str(work),
                                "--zenoh", f"tcp/127.0.0.1:{free_port()}", "--seed", "11"),
                           start_new_session=True, cwd=ROOT)
    try:
        t_end = time.monotonic() + 20
        while not site.exists():
            if time.monotonic() > t_end or sim.poll() is not None:
                raise SystemExit(f"{name}: the simulator did not start")
            time.sleep(0.1)
        time.sleep(0.5)
        rec = work / "rec"
        subprocess.run(lvmd("record", "--site", str(site), "--out", str(rec), "--duration", str(seconds), "--gzip"),
                       check=True, cwd=ROOT)
    finally:
        os.killpg(sim.pid, 15)
        sim.wait(10)
    out = GOLDEN / name
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(rec, out)
    (out / "observations.jsonl").unlink()    # the replay makes them again; the recording is the raw bytes
    subprocess.run(lvmd("replay", str(out), "--no-publish", "--points-out", str(out / "expected_points.jsonl")),
                   check=True, cwd=ROOT)
    shutil.rmtree(work, ignore_errors=True)
    size = sum(p.stat().st_size for p in out.iterdir())
    print(f"{name}: {size / 1e3:.0f} kB in {out.relative_to(ROOT)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", help="comma-separated scenarios (default: all)")
    ap.add_argument("--points-only", action="store_true",
                    help="keep the recordings, write expected_points.jsonl again (fusion changed, drivers did not)")
    args = ap.parse_args()
    names = args.only.split(",") if args.only else list(SCENARIOS)
    for n in names:
        if args.points_only:
            out = GOLDEN / n
            subprocess.run(lvmd("replay", str(out), "--no-publish", "--points-out", str(out / "expected_points.jsonl")),
                           check=True, cwd=ROOT)
        else:
            make(n, SCENARIOS[n])


if __name__ == "__main__":
    main()
