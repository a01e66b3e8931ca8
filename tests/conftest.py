"""Shared fixtures (free loopback ports for zenoh, never 7447; a fake DeviceLink), and the layers:
every test under tests/e2e/ is marked `e2e` (separate processes, OS transports), so
`pytest -m "not e2e"` runs the fast layer (tests/unit/)."""

from __future__ import annotations

import os

# One BLAS thread per process, set before numpy loads (here, in every xdist worker and in every
# process the tests start, which inherit it): the suite runs four workers and their live sessions on
# two cores, where OpenBLAS's own threads only contend (measured: the book-ordering calibration test
# took 114 s of CPU with them, 72 s without, and less wall time).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from pathlib import Path  # noqa: E402

import pytest

from lvmd.procs import free_port
from tests.support.links import RecordingLink

E2E = Path(__file__).parent / "e2e"


def pytest_configure(config) -> None:
    """Compile the tracker's step once, before any test runs (numba caches it in
    lvmd/fusion/__pycache__): the end-to-end tests' processes then load it instead of each
    compiling it at the same time."""
    from lvmd.fusion import kalman

    kalman.kernels()


#: The live calibrations: a simulated site and `lvmd calibrate --live` for 1–3 minutes each, about a
#: core each while they run. They run one after another on one worker (an xdist group, README's
#: `--dist loadgroup`), first: two at once with the rest of the suite left the machine without the
#: CPU their real-time sessions need (the workshop's failed in two runs of three).
LIVE_CALIBRATION = (
    "e2e/test_calibrate_workshop.py",
    "e2e/test_calibrate_cameras.py",
    "e2e/test_calibrate_mscms1.py",
    "e2e/test_calibrate_mscms1_book.py",
)
#: Then the modules that take longest (measured, `--durations`), so that the workers finish
#: together instead of one starting a long module last. Every other module is a group of its own,
#: so a module runs whole on one worker (its module fixtures, a shared live session, once).
LONGEST_FIRST = LIVE_CALIBRATION + (
    "unit/calibration/test_mscms1.py",
    "unit/calibration/test_ablations.py",
    "unit/calibration/test_carried_on.py",
    "e2e/test_lighthouse_usbmon.py",
    "unit/calibration/test_network.py",
    "e2e/test_signals.py",
    "e2e/test_design_cli.py",
    "e2e/test_netns.py",
    "e2e/test_e2e.py",
    "e2e/test_view_browser.py",
    "e2e/test_e2e_workshop.py",
    "e2e/test_e2e_trackers.py",
    "e2e/test_flood.py",
)


def _module(item) -> str:
    return Path(str(item.fspath)).as_posix()


def _rank(item) -> int:
    path = _module(item)
    return next((k for k, tail in enumerate(LONGEST_FIRST) if path.endswith(tail)), len(LONGEST_FIRST))


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if E2E in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.e2e)
        path = _module(item)
        live = any(path.endswith(tail) for tail in LIVE_CALIBRATION)
        item.add_marker(pytest.mark.xdist_group("live-calibration" if live else path))
    items.sort(key=_rank)  # stable: within a module, and among the rest, the order of collection


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def link() -> RecordingLink:
    return RecordingLink()
