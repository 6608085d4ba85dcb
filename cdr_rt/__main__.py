"""`python -m cdr_rt`: the same as `cdr-rt`."""

import sys

from cdr_rt.cli import main

sys.exit(main())
