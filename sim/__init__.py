"""composim simulation: the crossing world, the batch engine, experiments and the CLI."""

__version__ = "0.1.0"
