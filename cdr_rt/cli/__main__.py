"""`python -m cdr_rt.cli`: the same as `cdr-rt`."""

import sys

from cdr_rt.cli import main

sys.exit(main())
