"""`lvmd …`: the command line, one module per verb (README.md lists every verb).

Each verb module has `add_parser(sub)` and `run(args) -> int`; `lvmd.cli.main` builds the parser
from them and maps errors to exit codes. Verbs reach zenoh only through lvmd.bus (via
`lvmd.cli.sessions`). Nothing is imported here, so importing a verb module imports no other.
"""
