"""Shared fixtures: free loopback ports for zenoh (never 7447), a fake DeviceLink."""

from __future__ import annotations

import subprocess
import sys

import pytest

from lvmd.procs import free_port  # noqa: F401 - tests import it from here


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


class RecordingLink:
    """A DeviceLink that keeps what a driver reports."""

    def __init__(self) -> None:
        self.obs = []
        self.diags = []
        self.counters: dict[str, int] = {}
        self.states = []

    def observation(self, obs) -> None:
        self.obs.append(obs)

    def diag(self, event, **fields) -> None:
        self.diags.append((event, fields))

    def connected(self, up, reason="") -> None:
        self.states.append((up, reason))

    def count(self, counter, n=1) -> None:
        self.counters[counter] = self.counters.get(counter, 0) + n


@pytest.fixture
def link() -> RecordingLink:
    return RecordingLink()


def start_lvmd(*args: str) -> subprocess.Popen:
    """`python -m lvmd.cli ARGS` as its own process group (stopped with lvmd.procs.stop_group)."""
    return subprocess.Popen([sys.executable, "-m", "lvmd.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
