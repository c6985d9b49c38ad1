"""`python -m sim.cli`: the same command line as the `composim` script."""

import sys

from sim.cli import main

sys.exit(main())
