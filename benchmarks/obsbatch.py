"""lvm.obsbatch/1 against lvm.obs/1 JSON (issue 13 item 1): encode and decode cost per observation
and bytes per observation, for batches of 1, 4, 16, 64 and 256 observations, both in this process
(the ratio is what to read: this machine's absolute times move by ±30 %).

    .venv/bin/python benchmarks/obsbatch.py [--repeat 3]

The last two columns: an acquisition node's per-device encoder (lvmd/batch_encoder.py, the same
bytes) per observation, and how many times faster it is than `obsbatch.encode`.

The observations are an emScon tracker's (hybrid, a 3×3 covariance, 5 raw fields) and a Cricket
listener's (distance, 10 raw fields with strings), as the drivers make them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from lvmd import obsbatch  # noqa: E402
from lvmd.batch_encoder import DeviceEncoder  # noqa: E402
from lvmd.model import Observation  # noqa: E402

T0 = 1_765_000_000_000_000_000


def tracker(i: int) -> Observation:
    return Observation("shop", "lt-1", "SMR1", T0 + i * 10**6, i + 1, "hybrid",
                       {"d": 5.0 + i * 1e-4, "theta": 0.3, "phi": 0.1}, np.diag([1e-10, 4e-12, 4e-12]),
                       {"status": 0, "d_m": 5.0 + i * 1e-4, "hz_rad": 0.3, "ve_rad": 1.47, "temp_C": 20.1},
                       t_host_ns=T0 + i * 10**6)


def cricket(i: int) -> Observation:
    return Observation("shop", f"us-{i % 4:02d}", "A", T0 + i * 10**7, i // 4 + 1, "distance", {"d": 2.5},
                       np.array([[1e-4]]),
                       {"tof_us": 7300 + i, "T_C": 20.0, "c_m_s": 343.2, "offset_us": 12.0, "beacon_id": f"b{i % 4}",
                        "db": 1, "space": "cricket", "tm": 3, "format": "G CF", "listener": "cricket-A"},
                       t_device=1000 + i, t_host_ns=T0 + i * 10**7, flags=[])


def per_obs_us(fn, n_obs: int, seconds: float = 0.3) -> float:
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        reps += 1
    return (time.perf_counter() - t0) / reps / n_obs * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per figure; the fastest is kept")
    args = ap.parse_args()
    print("obs  batch | JSON enc  dec   bytes | batch enc  dec   bytes | enc+dec ratio JSON/batch"
          " | device enc  ratio")
    for name, make in (("tracker", tracker), ("cricket", cricket)):
        for n in (1, 4, 16, 64, 256):
            obs = [make(i) for i in range(n)]
            lines = [o.to_json() for o in obs]
            payload = obsbatch.encode(obs, "dev")
            device = DeviceEncoder("dev")
            assert device.encode(obs) == payload
            figs = [
                min(per_obs_us(f, n) for _ in range(args.repeat))
                for f in (
                    lambda: [o.to_json() for o in obs],  # noqa: B023
                    lambda: [Observation.from_json(x) for x in lines],  # noqa: B023
                    lambda: obsbatch.encode(obs, "dev"),  # noqa: B023
                    lambda: obsbatch.decode(payload),  # noqa: B023
                    lambda: device.encode(obs),  # noqa: B023
                )
            ]
            j_bytes = sum(len(x) for x in lines) / n
            b_bytes = len(payload) / n
            ratio = (figs[0] + figs[1]) / (figs[2] + figs[3])
            print(f"{name:8s} {n:4d} | {figs[0]:5.1f} {figs[1]:5.1f} {j_bytes:6.0f} | "
                  f"{figs[2]:5.1f} {figs[3]:5.1f} {b_bytes:6.0f} | {ratio:4.2f}"
                  f"                     | {figs[4]:5.1f} {figs[2] / figs[4]:5.2f}")


if __name__ == "__main__":
    main()
