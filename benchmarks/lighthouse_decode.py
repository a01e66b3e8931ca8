"""CPU per decoded Lighthouse hit (issue 31's goals), on the shared captures and WM1-wand (a wand
through a Watchman dongle, a tracker and a headset: tests/data/lighthouse/README.md).

Three stages, each timed in this process over `--repeat` runs (best of them, as machines here are
noisy): reading the capture's records (`drivers/usbmon.py`, the baseline), decoding every hit
(`drivers/lighthouse_capture.py`: configuration, reports, timing), and making the observations
(`drivers/lighthouse_obs.py`: two passes, OOTX, jitter, the calibrated inversion, batched per
station). Prints µs per hit of each and their ratio to the baseline, and libsurvive's own figure
where its reference decode printed one (`usbmon saw … (N s runtime)`: the whole run, tracking
included, so an upper bound of its decoding).

    python benchmarks/lighthouse_decode.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import gzip
import re
import time
from pathlib import Path

from drivers.lighthouse_capture import decode_capture
from drivers.lighthouse_obs import decode_observations
from drivers.lighthouse_receiver import Hit
from drivers.usbmon import read_usbmon

DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "lighthouse"
CAPTURES = {"lh2_test_cal.pcap.gz": "lh2_test_cal.ref.rec.gz", "index-lhv1.pcap.gz": "index-lhv1.ref.rec.gz",
            "WM1-wand.pcap.gz": "WM1-wand.ref.rec.gz"}  # fmt: skip


def _best(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _libsurvive_runtime(ref: Path) -> float | None:
    with gzip.open(ref, "rt", errors="replace") as f:
        for line in f:
            m = re.search(r"usbmon saw .* \(([\d.]+)s runtime\)", line)
            if m:
                return float(m.group(1))
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    for capture, ref in CAPTURES.items():
        path = DATA / capture
        t_read, records = _best(lambda p=path: sum(1 for _ in read_usbmon(p)), args.repeat)
        t_hits, hits = _best(lambda p=path: sum(isinstance(e.event, Hit) for e in decode_capture(p)), args.repeat)
        t_obs, dec = _best(lambda p=path: decode_observations(p), args.repeat)
        n_obs = len(dec.observations)  # type: ignore[attr-defined]
        lib = _libsurvive_runtime(DATA / ref)
        print(f"{capture}: {records} records, {hits} hits, {n_obs} observations")
        print(f"  read records     {1e6 * t_read / hits:7.2f} µs/hit   (baseline, ratio 1.00)")
        print(f"  decode hits      {1e6 * t_hits / hits:7.2f} µs/hit   ratio {t_hits / t_read:5.2f}")
        print(f"  observations     {1e6 * t_obs / hits:7.2f} µs/hit   ratio {t_obs / t_read:5.2f}")
        if lib is not None:
            print(f"  libsurvive's whole run (tracking included): {1e6 * lib / hits:7.2f} µs/hit")


if __name__ == "__main__":
    main()
