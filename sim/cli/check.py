"""`composim check`: a paper run's results files against the pinned reference."""

from __future__ import annotations

import sys
from pathlib import Path

from sim.errors import UsageError, shown


def cmd_check(args) -> int:
    """0 when the promise that applies holds (byte-identical in the reference's own
    environment, within tolerance in any other), 1 when it does not (each number beyond
    tolerance named on stdout), 2 on bad input."""
    from sim.io.ownership import check_path
    from sim.io.reference import RESULTS_FILES, compare_run

    run = Path(args.run)
    check_path(run, "RUN", output=False)  # a name too long, a loop of links: one line
    if args.reference is not None:
        check_path(Path(args.reference), "--reference", output=False)
    if not (run / "results.json").is_file():
        raise UsageError(f"RUN '{run}': not a paper run directory (no results.json)")
    reference = Path(args.reference) if args.reference is not None else None
    if reference is not None and not reference.is_dir():
        raise UsageError(f"--reference '{reference}': not a directory")
    for where, folder in (("RUN", run), ("the reference", reference)):
        if folder is None:
            continue
        missing = [name for name in RESULTS_FILES if not (folder / name).is_file()]
        if missing:
            raise UsageError(f"{where} '{folder}': no {', '.join(missing)}")
    try:
        comparison = compare_run(run, reference)
    except FileNotFoundError as exc:  # the default reference of the run's protocol
        raise UsageError(f"the reference: {exc.filename} is missing") from None
    except OSError as exc:
        raise UsageError(f"{exc.filename}: cannot read it ({exc.strerror})") from None
    except (ValueError, KeyError) as exc:
        raise UsageError(str(exc)) from None
    for line in comparison.summary():
        # one line each, whatever the paths in it hold (escaped: `shown`)
        print(shown(f"{run}: {line}" if not line.startswith(" ") else line), file=sys.stdout)
    return 0 if comparison.ok else 1
