"""`python -m lvmd.cli …`, as the `lvmd` entry point."""

import sys

from lvmd.cli.entry import main

sys.exit(main())
