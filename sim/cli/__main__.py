"""`python -m sim.cli`: the same command line as the `composim` script."""

from sim.cli import leave, main

leave(main())
