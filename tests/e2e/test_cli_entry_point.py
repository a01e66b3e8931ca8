"""The real `python -m lvmd.cli` entry point, given bad input, exits 2 with one clear line and no
traceback (issue 16 §3; the in-process cases: tests/unit/lvmd/test_cli_errors.py)."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from tests.support import GOLDEN as GOLDEN_DIR
from tests.support.bad_inputs import make_bad_inputs

GOLDEN = GOLDEN_DIR / "mscms1"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return make_bad_inputs(tmp_path_factory.mktemp("bad"))


@pytest.mark.parametrize("command,says", [
    ("run --site {d}/unknown_driver.toml", r"no driver named 'nosuch'"),
    ("replay {d}/cutgz --no-publish", r"--salvage"),
])
def test_the_real_entry_point_too(command, says, files):
    argv = [a.format(d=files) for a in command.split()]
    res = subprocess.run([sys.executable, "-m", "lvmd.cli", *argv], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "Traceback" not in res.stderr and re.search(says, res.stderr), res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
