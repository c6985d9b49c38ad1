"""Reading the results document of a paper run directory (its results.json)."""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = "results.json"  # the results document's file name inside a run directory


def load_results(run_dir) -> dict:
    """The results document of a paper run directory.

    Args:
        run_dir: The run directory (a path or a string).

    Returns:
        The parsed results.json, as `sim.experiments.paper` wrote it.
    """
    return json.loads((Path(run_dir) / RESULTS).read_text(encoding="utf-8"))
