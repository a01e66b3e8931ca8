"""Shared fixtures (free loopback ports for zenoh, never 7447; a fake DeviceLink), and the layers:
every test under tests/e2e/ is marked `e2e` (separate processes, OS transports), so
`pytest -m "not e2e"` runs the fast layer (tests/unit/)."""

from __future__ import annotations

from pathlib import Path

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


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if E2E in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.e2e)


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def link() -> RecordingLink:
    return RecordingLink()
