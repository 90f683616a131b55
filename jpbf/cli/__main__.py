"""`python -m jpbf.cli`: the `jpbf` command."""

import sys

from jpbf.cli import console

sys.exit(console())
