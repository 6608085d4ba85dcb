"""`python -m cdr_rt.faults [--only KIND,KIND] [--json FILE]`: the same as `cdr-rt faults`."""

import sys

from cdr_rt.cli import main

sys.exit(main(["faults", *sys.argv[1:]]))
