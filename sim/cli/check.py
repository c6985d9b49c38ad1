"""`composim check`: a paper run's results files against the pinned reference."""

from __future__ import annotations

import sys
from pathlib import Path

from sim.errors import UsageError


def cmd_check(args) -> int:
    """0 when the run is byte-identical to the reference or within tolerance of it, 1 when
    a number is beyond tolerance (each named on stdout), 2 on bad input."""
    from sim.io.reference import RESULTS_FILES, compare_run, reference_for

    run = Path(args.run)
    if not (run / "results.json").is_file():
        raise UsageError(f"RUN '{run}': not a paper run directory (no results.json)")
    reference = Path(args.reference) if args.reference is not None else None
    if reference is not None and not reference.is_dir():
        raise UsageError(f"--reference '{reference}': not a directory")
    try:
        comparison = compare_run(run, reference)
    except FileNotFoundError as exc:
        name = Path(exc.filename or "").name or "a results file"
        raise UsageError(
            f"{exc.filename or name}: missing (a paper run holds {', '.join(RESULTS_FILES)})"
        ) from None
    except (ValueError, KeyError) as exc:
        raise UsageError(str(exc)) from None
    if reference is None and not comparison.reference.is_dir():
        raise UsageError(f"no reference at {reference_for('paper')}")
    for line in comparison.summary():
        print(f"{run}: {line}" if not line.startswith(" ") else line, file=sys.stdout)
    return 0 if comparison.holds else 1
