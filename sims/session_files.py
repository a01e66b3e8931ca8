"""What a calibration scenario writes as its simulation starts: the plan and the truth (TOML), each
replaced atomically, so that a reader polling for the file never sees half of it."""

from __future__ import annotations

from pathlib import Path

from lvmd.tables import dump_site_toml


def write_session_files(scenario: str, plan_out: str | None, plan: dict, truth_out: str | None, truth: dict) -> None:
    """Write `plan` to plan_out and `truth` to truth_out (either may be None: not asked for)."""
    for path, doc, what in ((plan_out, plan, "calibration plan"), (truth_out, truth, "truth")):
        if path:
            tmp = Path(path + ".tmp")
            tmp.write_text(dump_site_toml(doc, f"{what} written by `lvmd sim --scenario {scenario}`"))
            tmp.replace(path)
