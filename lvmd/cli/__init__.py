"""`lvmd …`: the command line, one module per verb (README.md lists every verb).

Each verb module has `add_parser(sub)` and `run(args) -> int`; `main` parses and maps errors to
exit codes. Verbs reach zenoh only through lvmd.bus (via `lvmd.cli.sessions`).
"""

from lvmd.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
