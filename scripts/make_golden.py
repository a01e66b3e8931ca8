"""Regenerate the golden recordings of tests/data/golden/: for each scenario, `lvmd sim` serves
the simulated devices, `lvmd record` records them for a few seconds, and `lvmd replay` writes the
expected lvm.point/1 output. Run it only when a driver or the fusion changes on purpose, and say
why in the commit: tests/unit/lvmd/test_golden.py diffs every replay against these files.

    .venv/bin/python scripts/make_golden.py [--only mscms1,workshop] [--points-only | --rewrite]

The recordings are plain `lvm.rec/2` text (text protocols as escaped strings, binary ones as hex),
one line per chunk, with the provenance in every header (scenario, seed, this script), so a change
shows in a diff. `--rewrite` writes the recordings there again in the current format, the events
unchanged (after a format change), and adds the provenance.
"""

from __future__ import annotations

import argparse
import gzip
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
SCENARIOS = {"mscms1": 5.0, "workshop": 4.0, "lighthouse-deck": 2.0, "lighthouse-usb": 1.5}
SEED = 11



def lvmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "lvmd.cli", *args]


def provenance(name: str) -> dict[str, str]:
    return {"scenario": name, "seed": str(SEED), "made_by": "scripts/make_golden.py"}


def provenance_args(name: str) -> list[str]:
    return [a for k, v in provenance(name).items() for a in ("--provenance", f"{k}={v}")]


def rewrite(name: str) -> None:
    """The recordings of `name` again, in the current lvm.rec format and plain, events unchanged."""
    from drivers.recording import RecordWriter, chunk_bytes, chunk_fields, read_recording
    from lvmd.record import recordings

    out = GOLDEN / name
    for dev, path in recordings(out).items():
        opener = gzip.open if str(path).endswith(".gz") else open
        with opener(path, "rt", encoding="utf-8") as f:
            header, events = read_recording(str(path), f)
        header.pop("format")
        header.setdefault("provenance", provenance(name))
        target = out / f"{dev}.rec.jsonl"
        with open(str(target) + ".tmp", "w", encoding="utf-8") as f:
            w = RecordWriter(f, header)
            for ev in events:
                if ev["ev"] in ("rx", "tx") and "can" not in ev:
                    data = chunk_bytes(ev)
                    ev = {k: v for k, v in ev.items() if k not in ("data", "text")} | chunk_fields(data)
                w.append(ev)
        os.replace(str(target) + ".tmp", target)
        if path != target:
            path.unlink()
        print(f"{name}/{dev}: {len(events)} events -> {target.relative_to(ROOT)}")


def make(name: str, seconds: float) -> None:
    work = Path(tempfile.mkdtemp(prefix=f"golden-{name}-"))
    site = work / "site.toml"
    sim = subprocess.Popen(lvmd("sim", "--scenario", name, "--site-out", str(site), "--dir", str(work),
                                "--zenoh", f"tcp/127.0.0.1:{free_port()}", "--seed", str(SEED)),
                           start_new_session=True, cwd=ROOT)
    try:
        t_end = time.monotonic() + 20
        while not site.exists():
            if time.monotonic() > t_end or sim.poll() is not None:
                raise SystemExit(f"{name}: the simulator did not start")
            time.sleep(0.1)
        time.sleep(0.5)
        rec = work / "rec"
        subprocess.run(lvmd("record", "--site", str(site), "--out", str(rec), "--duration", str(seconds),
                            *provenance_args(name)), check=True, cwd=ROOT)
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
    ap.add_argument("--rewrite", action="store_true",
                    help="write the recordings again in the current format, events unchanged")
    args = ap.parse_args()
    names = args.only.split(",") if args.only else list(SCENARIOS)
    for n in names:
        if args.rewrite:
            rewrite(n)
        elif args.points_only:
            out = GOLDEN / n
            subprocess.run(lvmd("replay", str(out), "--no-publish", "--points-out", str(out / "expected_points.jsonl")),
                           check=True, cwd=ROOT)
        else:
            make(n, SCENARIOS[n])


if __name__ == "__main__":
    main()
