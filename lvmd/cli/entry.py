"""The `lvmd` console script and `python -m lvmd.cli`: the signal handlers first (lvmd.cli.signals),
then the verbs' imports, so that a signal at any moment after the first few milliseconds stops
`lvmd` with an exit status instead of a traceback."""

from __future__ import annotations


def main() -> int:
    from lvmd.cli import signals

    signals.install()
    try:
        from lvmd.cli.main import main as lvmd_main
    except KeyboardInterrupt:  # a signal while the verbs are imported
        rc = signals.exit_status()
    else:
        try:
            rc = lvmd_main()
        except KeyboardInterrupt:  # a short verb's signal between its return and the line below
            rc = signals.exit_status()
    signals.exiting()
    return rc
