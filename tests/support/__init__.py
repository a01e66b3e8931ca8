"""What the tests share (and only the tests: benchmarks and scripts use `sims.networks`):
the repository's paths, a DeviceLink that keeps what a driver reports, `lvmd` as a process,
the Cricket simulator's bytes through the real driver, the wire contract's example."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "data" / "golden"
