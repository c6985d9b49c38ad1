"""The `composim` command line: parse, call the experiment, render.

Every command parses and checks its options first (bad input: one line on stderr, exit 2,
nothing written), runs, then renders rows as a table, JSON or CSV on stdout. Progress and
timings go to stderr. The command line sits on top of every role of composim and is the
one part of `sim` that draws (through `viz`).
"""

from __future__ import annotations

import os
import signal
import sys
import weakref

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
    if name == "check":
        from sim.cli.check import cmd_check

        return cmd_check
    if name == "sweep":
        from sim.cli.sweep import cmd_sweep

        return cmd_sweep
    from sim.cli.audit import cmd_audit

    return cmd_audit


def build_parser():
    from sim import __version__
    from sim.cli.parser import build_parser as build

    return build(DESCRIPTION, __version__)


PATH_OPTIONS = {
    "out": "--out",
    "rrd": "--rrd",
    "example": "--example",
    "file": "FILE",
    "run": "RUN",
    "reference": "--reference",
}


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


class Interrupted(KeyboardInterrupt):
    """SIGINT (Ctrl-C) as composim raises it (exit status 130).

    Temporary files are removed, worker processes are ended, and the run directory's
    manifest keeps "status": "incomplete".
    """


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same clean-up runs (exit status 143)."""


EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}
REPEAT_S = 0.25  # [s] between two checks that the interrupt was not swallowed
_driver: int | None = None  # the process whose main() installed the handlers
_received: int | None = None  # the first SIGINT or SIGTERM it received
_raised = None  # weak reference to the exception it raised
_reported = False  # the interrupt reached main(): its one line is being written


def _on_signal(signum, frame):
    """SIGINT and SIGTERM: the first one ends the command (KeyboardInterrupt or Terminated).

    From then on the process is ending: further signals are ignored, so that the clean-up
    (temporary files removed, workers ended) runs to its end, and the noise that libraries
    make while they are torn down (logging, warnings, exceptions in threads, finalizers
    and atexit callbacks) is silenced, so the exit is one line.
    """
    global _received
    if os.getpid() != _driver:  # a forked worker before its own signal policy is set
        if signum == signal.SIGTERM:  # the driver ending it: do so at once
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
        return
    for s in EXIT_STATUS:
        signal.signal(s, signal.SIG_IGN)
    _received = signum
    _silence()
    if hasattr(signal, "setitimer"):
        signal.signal(signal.SIGALRM, _repeat)
        signal.setitimer(signal.ITIMER_REAL, REPEAT_S, REPEAT_S)
    raise _exception(signum)


def _exception(signum: int) -> KeyboardInterrupt:
    """The exception of `signum`, remembered (weakly) to tell whether it was swallowed."""
    global _raised
    exc = Terminated() if signum == signal.SIGTERM else Interrupted()
    _raised = weakref.ref(exc)
    return exc


def _repeat(signum, frame):
    """Raise the interrupt again if it was swallowed: a C extension whose import it cut
    short may clear it (NumPy registering its types with `abc`), or library code may catch
    and keep it, and the command would run on. While the interrupted code handles it (an
    `except` or `finally` on its path, or an error raised there), it is on its way to
    main() and the clean-up runs undisturbed; once main() has it, the checks stop."""
    if _reported:
        signal.setitimer(signal.ITIMER_REAL, 0)
    elif _received is not None and not _on_its_way():
        raise _exception(_received)


def _on_its_way() -> bool:
    """Whether the interrupt raised last is among the exceptions being handled where the
    signal handler was called (the handled one and those it was raised from or during)."""
    raised = _raised() if _raised is not None else None
    todo, seen = [sys.exc_info()[1]], set()
    while todo:
        exc = todo.pop()
        if exc is None or id(exc) in seen:
            continue
        if raised is not None and exc is raised:
            return True
        seen.add(id(exc))
        todo += [exc.__context__, exc.__cause__]
    return False


def _silence() -> None:
    """Nothing but composim's one line may reach stderr once the command is interrupted."""
    import warnings

    warnings.simplefilter("ignore")
    sys.unraisablehook = lambda unraisable: None
    if "logging" in sys.modules:  # whoever logs has imported it
        sys.modules["logging"].disable(sys.modules["logging"].CRITICAL)
    if "threading" in sys.modules:
        sys.modules["threading"].excepthook = lambda args: None


def _install_handlers() -> dict | None:
    """Install the SIGINT and SIGTERM handlers; returns the previous ones (None: not the
    main thread, where Python allows no handler: composim embedded in a program)."""
    global _driver, _received, _reported
    try:
        previous = {s: signal.signal(s, _on_signal) for s in EXIT_STATUS}
    except ValueError:
        return None
    _driver, _received, _reported = os.getpid(), None, False
    return previous


def _interrupted(exc: BaseException | None) -> int:
    """End what the command started, print the one line and return the exit status."""
    global _reported
    _reported = True
    if _received is not None and hasattr(signal, "setitimer"):
        signal.setitimer(signal.ITIMER_REAL, 0)
    signum = _received or (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
    if _received is not None:
        pool = sys.modules.get("sim.parallel.pool")
        if pool is not None:  # without it no worker process was ever started
            pool.end_descendants()
    notes = [n for n in getattr(exc, "__notes__", ()) if isinstance(n, str)]
    word = "terminated" if signum == signal.SIGTERM else "interrupted"
    print(_one_line("; ".join([f"composim: {word}", *notes])), file=sys.stderr, flush=True)
    return EXIT_STATUS[signum]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `composim` console script; returns the exit status.

    0 on success, 2 on bad input (one line on stderr), 130 on SIGINT, 143 on SIGTERM (one
    line, at whatever moment the signal comes), 1 on an internal failure (a bug: with its
    traceback).
    """
    previous = _install_handlers()  # first: every later moment is covered
    try:
        status = _main(argv)
    except BaseException as exc:  # an interrupt during the handling of another exception
        if _received is None and not isinstance(exc, KeyboardInterrupt):
            raise
        status = _interrupted(exc)
    if _received is not None:  # the process is ending: keep the handlers and the silence
        return EXIT_STATUS[_received]
    if previous is not None:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return status


def _main(argv: list[str] | None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help(sys.stderr)
            return 2
        _check_paths(args)
        status = _command(args.command)(args)
    except KeyboardInterrupt as exc:
        return _interrupted(exc)
    except BaseException as exc:
        # An interrupt may surface as another exception: a C extension whose import it cut
        # short ("ImportError: initialization failed"), a worker that could not start, a
        # cancelled task. Once a signal came, every way out is the interrupt's.
        if _received is not None:
            return _interrupted(exc)
        return _failure(exc)
    if _received is not None:  # the signal came while a library swallowed its exception
        return _interrupted(None)
    return status


def _failure(exc: BaseException) -> int:
    """The exit status of a command that raised `exc` (no signal involved)."""
    if isinstance(exc, UsageError):
        print(f"composim: error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    if isinstance(exc, BrokenPipeError):
        return 0
    if isinstance(exc, MemoryError):  # a size the machine cannot hold: say so in one line
        print(
            "composim: error: out of memory; use smaller sizes (--samples, --trials, --reps, "
            "--test-samples, --chunk-trials)",
            file=sys.stderr,
        )
        return 2
    if not isinstance(exc, Exception):  # SystemExit, GeneratorExit: not ours to report
        raise exc
    import traceback

    traceback.print_exception(exc)
    print("composim: internal error (this is a bug; the traceback is above)", file=sys.stderr)
    return 1
