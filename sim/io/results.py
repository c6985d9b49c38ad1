"""The results document of a paper run directory (results.json)."""

from __future__ import annotations

import json
from pathlib import Path

RESULTS = "results.json"


def load_results(run_dir) -> dict:
    """The results document of a paper run directory."""
    return json.loads((Path(run_dir) / RESULTS).read_text(encoding="utf-8"))
