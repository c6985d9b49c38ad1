"""The paper's numbers: the one module that opens sim/data/paper_numbers.toml.

The numbers are only ever compared against, never used to compute or adjust a result.
"""

from __future__ import annotations

import tomllib
from importlib import resources

NUMBERS_FILE = "data/paper_numbers.toml"  # inside the `sim` package (package data)
# Sample sizes behind the paper's numbers, per suite (paper_numbers.toml [protocol]).
PAPER_N = {
    "open_loop": 300_000,
    "closed_loop": 30_000,
    "closed_loop_sensitivity": 30_000,
    "finite_calibration": 400,
}


def load_paper_numbers() -> dict:
    """The paper's numbers (package data sim/data/paper_numbers.toml), for comparison only."""
    with resources.files("sim").joinpath(NUMBERS_FILE).open("rb") as f:
        return tomllib.load(f)
