"""What every command shares: options into configs, output formats, run directories."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from sim.errors import UsageError, shown
from sim.io.formats import Column, to_csv, to_json, to_table
from sim.options import OptionTable, read_all

FORMATS = ("table", "json", "csv")


def log(message: str) -> None:
    """A line for people on stderr (stdout holds results).

    The line is escaped (`shown`): a path or a name in it that holds a line break or an
    escape sequence stays on the line, and the terminal shows it instead of obeying it.
    """
    print(shown(message), file=sys.stderr, flush=True)


def check_format(args) -> str:
    if args.format not in FORMATS:
        raise UsageError(f"--format: '{args.format}' is not one of {', '.join(FORMATS)}")
    return args.format


def config_of(args, table: OptionTable, build):
    """The experiment config that `build` makes of the options of `table` in `args`."""
    return build(read_all(table, {o.key: getattr(args, o.key) for o in table}))


def emit(args, document: dict, columns: list[Column]) -> None:
    """The document's rows on stdout as a table, JSON (the whole document) or CSV."""
    fmt = args.format
    if fmt == "json":
        sys.stdout.write(to_json(document))
    elif fmt == "csv":
        sys.stdout.write(to_csv(document["rows"], lists="columns"))
    else:
        sys.stdout.write(to_table(document["rows"], columns))


RERUN_SIGNATURE = b"RRF2"  # the first bytes of every Rerun recording file


def rrd_path(args) -> Path | None:
    """The checked --rrd path (refused before any work), or None.

    With --force an existing recording is replaced; never a link, a device, a FIFO, or a
    file that is not a Rerun recording; and a path the system cannot write (a name too
    long, a loop of links, a folder that is a file or not writable) is refused in one line
    (`sim.io.ownership.check_output_file`).
    """
    if getattr(args, "rrd", None) is None:
        return None
    from sim.io.ownership import check_output_file

    path = Path(args.rrd)
    check_output_file(
        path, force=args.force, what="recording", option="--rrd", signature=RERUN_SIGNATURE
    )
    return path


def open_run(args, command: str, config: dict):
    """The run directory of --out (None without --out)."""
    if not getattr(args, "out", None):
        return None
    from sim.io.rundir import RunDirectory

    return RunDirectory(Path(args.out), command=command, config=config, force=args.force)


def write_summaries(run, rows, columns, extra: str = "") -> None:
    """summary.csv and summary.md of a run directory."""
    run.write_text("summary.csv", to_csv(rows, lists="columns"))
    table = to_table(rows, columns)
    run.write_text(
        "summary.md", f"# composim {run.manifest['command']}\n\n```\n{table}```\n{extra}"
    )


def progress(stage: str, total: int):
    """A progress callback (trials done) that updates one line on a terminal."""
    state = {"done": 0, "t0": time.perf_counter()}

    def tick(n: int) -> None:
        state["done"] += n
        if sys.stderr.isatty():
            rate = state["done"] / max(time.perf_counter() - state["t0"], 1e-9)
            print(
                f"\r{stage}: {state['done']}/{total} trials ({rate:,.0f}/s)",
                end="",
                file=sys.stderr,
            )
            if state["done"] >= total:
                print(file=sys.stderr)

    return tick
