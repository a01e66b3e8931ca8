"""Bad inputs for the CLI's error tests: site files wrong in every way a person gets them wrong,
a file where a directory belongs, recordings cut in the middle (from the MScMS-I golden session)."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

from lvmd.tables import dump_site_toml
from sims.cricket import mscms1_world, site_document
from tests.support import GOLDEN as GOLDEN_DIR

GOLDEN = GOLDEN_DIR / "mscms1"


def make_bad_inputs(d: Path) -> Path:
    """Writes them into `d`; returns `d`."""
    world = mscms1_world(seed=1, clean=True)
    good = dump_site_toml(site_document(world, {l.device_id: "loop://" for l in world.listeners}))
    (d / "good.toml").write_text(good)
    (d / "empty.toml").write_text("")
    (d / "broken.toml").write_text("site = [unclosed\n")
    (d / "binary.toml").write_bytes(b"\xff\xfe\x00")
    (d / "wrongtype.toml").write_text(good.replace('epoch_window_s = ', 'epoch_window_s = "x" #', 1))
    (d / "unknown_driver.toml").write_text(good.replace('driver = "cricket"', 'driver = "nosuch"', 1))
    (d / "bad_option.toml").write_text(good.replace('target = "A"', 'target = 5', 1))
    (d / "no_target.toml").write_text(good.replace('\ntarget = "A"', '', 1))
    (d / "typo_option.toml").write_text(good.replace('\ntarget = "A"', '\ntraget = "A"', 1))
    (d / "file.txt").write_text("not a directory\n")
    plan = {"calibration": {"method": "network", "estimate": ["us-*"],
                            "body": [{"id": "probe", "targets": {"A": [0.0, 0.0, 0.54], "B": [0.0, 0.0, 0.09]}}],
                            "station": [{"id": "s1", "body": "probe", "t_start_ns": 0, "t_end_ns": 10}]}}
    (d / "plan.toml").write_text(dump_site_toml(plan))
    plan["calibration"]["method"] = "cameras"
    (d / "magic_plan.toml").write_text(dump_site_toml(plan))
    plan["calibration"]["method"] = "network"
    plan["calibration"]["body"][0]["targets"] = {"A": [0.0, 0.0, 0.54]}
    (d / "one_target_plan.toml").write_text(dump_site_toml(plan))
    (d / "adir").mkdir()
    # recordings cut in the middle: a plain one mid-line, a gzip one mid-stream
    for name in ("cut", "cutgz"):
        (d / name).mkdir()
        shutil.copy(GOLDEN / "site.toml", d / name / "site.toml")
        shutil.copy(GOLDEN / "cricket-B.rec.jsonl", d / name / "cricket-B.rec.jsonl")
    text = (GOLDEN / "cricket-A.rec.jsonl").read_bytes()
    (d / "cut" / "cricket-A.rec.jsonl").write_bytes(text[: len(text) // 2])
    raw = gzip.compress(text)                   # the gzip form of a recording, cut mid-stream
    (d / "cutgz" / "cricket-A.rec.jsonl.gz").write_bytes(raw[: len(raw) // 2])
    return d
