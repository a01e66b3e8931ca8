"""One observation's work on warm and on cold caches (issue 13): part of why a daemon's CPU per
observation is ≈ 3× what a loop of the same code costs (the rest: its reads, wake-ups and zenoh).

A benchmark loop runs the same function thousands of times back to back: its code and data stay in
the CPU's caches. In the daemon each device's report is one event among ≈ 2,000 a second from 19
devices in four processes on two cores, so every event starts on caches that other work has just
filled. This script times each stage of a Wii camera's report, the workshop's commonest
observation, both ways in the same process:

- warm: the stage called back to back;
- cold: after a pass over 4 MiB of memory (four times this machine's L2) and some unrelated Python
  (JSON of 3,000 small dicts), which is what the other threads do between two reports.

    .venv/bin/python benchmarks/coldpath.py [--n 3000]

Stages: `ir_blobs` (the report's bytes → blobs), `observations` (blobs → an `angles` observation with
its covariance, lvmd.sensors.camera), stamp + encode (sequence number, lvm.obsbatch/1 bytes of a
one-observation batch, lvmd.batch_encoder). The ratio cold / warm is what to read.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.wiimote import WiimoteDriver, ir_blobs  # noqa: E402
from lvmd.batch_encoder import DeviceEncoder  # noqa: E402
from lvmd.sequence import SeqStamper  # noqa: E402
from lvmd.site import parse_site  # noqa: E402
from sims.wiimote import pack_extended  # noqa: E402

CAMERA = {"size": [1024, 768], "f": [1236.0, 1236.0], "c": [512.0, 384.0], "k": [-0.05, 0.01, 0.0, 0.0, 0.0],
          "sigma_px": 0.5}


class _Link:
    def observation(self, obs) -> None: ...
    def diag(self, event, **fields) -> None: ...
    def connected(self, up, reason="") -> None: ...
    def count(self, counter, n=1) -> None: ...


def camera_stages() -> dict[str, Callable[[], object]]:
    site = parse_site({
        "site": {"name": "cams"},
        "sensor": [{"id": "cam-1", "kind": "angles", "position": [0, -3, 2.5], "rotation": [0.3, 0.1, 0.0],
                    "sigma": {"theta": 1e-3, "phi": 1e-3}, "camera": CAMERA}],
        "device": [{"id": "wii-1", "driver": "wiimote", "transport": "hidstream://127.0.0.1:1", "sensor": "cam-1",
                    "target": "M", "ir_mode": "extended"}],
    })
    driver = WiimoteDriver(site.devices["wii-1"], site, _Link())
    report = bytes([0x33, 0, 0, 0x80, 0x80, 0x80]) + pack_extended([(0, 400, 300, 3)])
    half: dict = {}
    blobs = ir_blobs(report, half)
    assert blobs, "the test report holds a blob"
    encoder, stamper = DeviceEncoder("wii-1"), SeqStamper()

    def stamp_encode() -> bytes:
        o = driver.observations(blobs, 1_000_000_000)[0]
        stamper.stamp(o)
        return encoder.encode([o])

    return {
        "ir_blobs": lambda: ir_blobs(report, half),
        "observations": lambda: driver.observations(blobs, 1_000_000_000),
        "observations + stamp + encode": stamp_encode,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=3000, help="calls per stage and way (default 3000)")
    a = ap.parse_args()
    memory = np.random.default_rng(1).random(512 * 1024)  # 4 MiB
    other = [{f"k{i}": i} for i in range(3000)]

    def evict() -> None:
        memory.sum()
        json.dumps(other)

    print(f"{'stage':32s} {'warm µs':>9s} {'cold µs':>9s} {'cold/warm':>9s}  (medians of {a.n})")
    for name, fn in camera_stages().items():
        warm, cold = [], []
        for _ in range(a.n):
            t0 = time.perf_counter_ns()
            fn()
            warm.append(time.perf_counter_ns() - t0)
        for _ in range(a.n):
            evict()
            t0 = time.perf_counter_ns()
            fn()
            cold.append(time.perf_counter_ns() - t0)
        w, c = np.median(warm) / 1e3, np.median(cold) / 1e3
        print(f"{name:32s} {w:9.1f} {c:9.1f} {c / w:9.2f}")


if __name__ == "__main__":
    main()
