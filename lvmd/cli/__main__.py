"""`python -m lvmd.cli …`, as the `lvmd` entry point."""

import sys

from lvmd.cli.main import main

sys.exit(main())
