"""Issue 34 item 2: an undetermined calibration is a clear message naming what is undetermined
(sensors, stations) and what to add, exit 2, never an internal error ("Factor is exactly
singular"). Seed-003 networks (lt-1 held; cameras and beacons estimated) drawn ±1 m / ±90° and
±2 m / ±180° off the truth, the drawings of the outside check."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from lvmd.calibration.adjust import Undetermined, covariance, undetermined_columns
from lvmd.calibration.undetermined import named_blocks
from lvmd.cli.main import main
from lvmd.tables import dump_site_toml
from sims import calsession as calsim


def _session(d, seed: int, off_m: float, off_deg: float) -> None:
    rng = np.random.default_rng(seed)
    sensors = calsim.network(rng)
    poses = calsim.stations(rng, 12)
    obs = calsim.observe(rng, sensors, poses)
    site = calsim.site_document(sensors, rng, off_m, np.radians(off_deg), held=["lt-1"])
    (d / "site.toml").write_text(dump_site_toml(site))
    (d / "plan.toml").write_text(dump_site_toml(calsim.plan_document([s["id"] for s in sensors[1:]])))
    (d / "obs.jsonl").write_text("".join(o.to_json() + "\n" for o in obs))


def _calibrate(d) -> int:
    return main(["calibrate", "--site", str(d / "site.toml"), "--plan", str(d / "plan.toml"), "--obs",
                 str(d / "obs.jsonl"), "--site-out", str(d / "cal.toml")])


@pytest.mark.parametrize("seed", [5, 9, 11])
def test_a_rough_drawing_that_leaves_sensors_undetermined_names_them(tmp_path, capsys, seed):
    # these seeds' ±1 m/±90° drawings ended in "internal error … Factor is exactly singular" (exit 70)
    _session(tmp_path, seed, 1.0, 90.0)
    rc = _calibrate(tmp_path)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "internal error" not in err and "singular" not in err, err
    last = err.strip().splitlines()[-1]
    assert "the calibration is undetermined" in last, last
    assert "sensor(s) " in last and ("cam-" in last or "us-" in last), last
    assert "set aside" in last and "Add stations" in last, last
    assert not (tmp_path / "cal.toml").exists()  # nothing half-calibrated is written


def test_a_drawing_that_starts_no_station_says_so_once_per_reason(tmp_path, capsys):
    _session(tmp_path, 1, 2.0, 180.0)
    rc = _calibrate(tmp_path)
    err = capsys.readouterr().err
    assert rc == 2, err
    last = err.strip().splitlines()[-1]
    assert "no station's body pose can be started (s1, s2," in last, last
    assert last.count("no target could be localised") == 1 and "nearer the truth" in last, last


def test_the_null_space_names_the_columns_no_observation_fixes():
    # rows see x0 + x1 (not apart), x2 alone, never x3; x4 with x2
    A = sp.csr_matrix(np.array([[1.0, 1.0, 0, 0, 0], [2.0, 2.0, 0, 0, 0], [0, 0, 1.0, 0, 0], [0, 0, 1.0, 0, 1.0]]))
    assert list(undetermined_columns(A, None)) == [0, 1, 3]
    with pytest.raises(Undetermined) as e:
        covariance(A, None)
    assert list(e.value.columns) == [0, 1, 3]
    full = sp.csr_matrix(np.eye(4) + 0.1)
    assert undetermined_columns(full, None).size == 0


def test_a_datum_constraint_removes_its_direction_from_the_null_space():
    # two points on a line seen only by their difference: the shift is free, and a constraint on
    # their sum (the datum) fixes it
    A = sp.csr_matrix(np.array([[1.0, -1.0]]))
    assert list(undetermined_columns(A, None)) == [0, 1]
    assert undetermined_columns(A, np.array([[1.0], [1.0]])).size == 0


def test_blocks_are_named_by_their_columns():
    blocks = [(0, 6, "sensor", "cam-1"), (6, 3, "sensor", "us-1"), (9, 6, "station", "s1")]
    assert named_blocks(blocks, np.array([7, 10])) == {"sensor": ["us-1"], "station": ["s1"]}
