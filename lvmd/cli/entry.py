"""The `lvmd` console script and `python -m lvmd.cli`: the signal handlers first (lvmd.cli.signals),
then the verbs' imports, so that a signal at any moment after the first few milliseconds stops
`lvmd` with an exit status instead of a traceback."""

from __future__ import annotations


def main() -> int:
    from lvmd.cli import signals

    # Until a verb takes signals over, the first signal raises KeyboardInterrupt wherever this
    # thread is (installing the handlers, importing the verbs, a short verb's work); only the first
    # raises, so one handler here catches it. Seen in CI: a demo's simulator stopped while it was
    # starting the signal watcher thread.
    try:
        signals.install()
        from lvmd.cli.main import main as lvmd_main

        rc = lvmd_main()
    except KeyboardInterrupt:
        rc = signals.exit_status()
    try:
        signals.exiting()
    except KeyboardInterrupt:  # the first signal, arriving just now: no other will raise
        rc = signals.exit_status()
        signals.exiting()
    return rc
