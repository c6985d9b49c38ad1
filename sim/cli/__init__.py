"""The `composim` command line: parse, call the experiment, render.

Every command parses and checks its options first (bad input: one line on stderr, exit 2,
nothing written), runs, then renders rows as a table, JSON or CSV on stdout. Progress and
timings go to stderr. The command line sits on top of every role of composim and is the
one part of `sim` that draws (through `viz`).
"""

from __future__ import annotations

import signal
import sys

from sim.errors import UsageError

DESCRIPTION = "composim: a 2D robot simulator showing that marginal calibration does not compose"


def _command(name: str):
    """The function of a command (imported on use, so each command loads only its code)."""
    if name in ("openloop", "calibration", "closedloop"):
        from sim.cli import experiments

        return getattr(experiments, f"cmd_{name}")
    if name == "trial":
        from sim.cli.trial import cmd_trial

        return cmd_trial
    if name == "paper":
        from sim.cli.paper import cmd_paper

        return cmd_paper
    if name == "sweep":
        from sim.cli.sweep import cmd_sweep

        return cmd_sweep
    from sim.cli.audit import cmd_audit

    return cmd_audit


def build_parser():
    from sim import __version__
    from sim.cli.parser import build_parser as build

    return build(DESCRIPTION, __version__)


PATH_OPTIONS = {"out": "--out", "rrd": "--rrd", "example": "--example", "file": "FILE"}


def _check_paths(args) -> None:
    """Refuse a path that is not UTF-8 (undecodable bytes in argv): Arrow and Rerun cannot
    open it, and it would fail after the work instead of before it."""
    for key, option in PATH_OPTIONS.items():
        value = getattr(args, key, None)
        if value is None:
            continue
        try:
            str(value).encode("utf-8")
        except UnicodeEncodeError:
            shown = str(value).encode("utf-8", "backslashreplace").decode("ascii", "replace")
            raise UsageError(f"{option}: '{shown}' is not a UTF-8 path") from None


def _one_line(message: str) -> str:
    """The message with line breaks and other control characters escaped (a value quoted in
    it may hold them: `--rho=$'1\\n2'`, a name in a sweep file), so it stays one line."""
    import re

    return re.sub(
        r"[\x00-\x1f\x7f-\x9f\u2028\u2029]",
        lambda m: m.group().encode("unicode_escape").decode("ascii"),
        message,
    )


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same clean-up runs (exit status 143).

    Temporary files are removed, worker processes are ended, and the run directory's
    manifest keeps "status": "incomplete".
    """


def _on_sigterm(signum, frame):
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `composim` console script; returns the exit status.

    0 on success, 2 on bad input (one line on stderr), 130 on SIGINT, 143 on SIGTERM,
    1 on an internal failure (a bug: with its traceback).
    """
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread (composim embedded in a program): leave signals
        previous = None
    try:
        return _main(argv)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help(sys.stderr)
            return 2
        _check_paths(args)
        return _command(args.command)(args)
    except UsageError as exc:
        print(f"composim: error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        if isinstance(exc, Terminated):
            print("composim: terminated", file=sys.stderr)
            return 143
        print("composim: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except MemoryError:  # a size the machine cannot hold: say so in one line
        print(
            "composim: error: out of memory; use smaller sizes (--samples, --trials, --reps, "
            "--test-samples, --chunk-trials)",
            file=sys.stderr,
        )
        return 2
    except Exception:  # an internal failure: say so, with the traceback for a bug report
        import traceback

        traceback.print_exc()
        print("composim: internal error (this is a bug; the traceback is above)", file=sys.stderr)
        return 1
