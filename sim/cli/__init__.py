"""The `composim` command line: parse, call the experiment, render.

Every command parses and checks its options first (bad input: one line on stderr, exit 2,
nothing written), runs, then renders rows as a table, JSON or CSV on stdout. Progress and
timings go to stderr. The command line sits on top of every role of composim and is the
one part of `sim` that draws (through `viz`).
"""

from __future__ import annotations

import os
import re
import signal
import sys
import weakref

from sim.errors import UsageError, shown

DESCRIPTION = "composim: a 2D robot simulator showing that marginal calibration does not compose"


def _command(name: str):
    """The function of a command (imported on use, so each command loads only its code)."""
    from sim.experiments.registry import EXPERIMENTS, resolve

    if name in EXPERIMENTS:
        return resolve(EXPERIMENTS[name].command)
    if name == "paper":
        from sim.cli.paper import cmd_paper

        return cmd_paper
    if name == "check":
        from sim.cli.check import cmd_check

        return cmd_check
    if name == "sweep":
        from sim.cli.sweep import cmd_sweep

        return cmd_sweep
    if name == "plugins":
        from sim.cli.plugins import cmd_plugins

        return cmd_plugins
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


# Bounds of an error line: a value quoted in it (or a word of it) longer than VALUE_CHARS
# shows its first KEPT_CHARS and its length, `'aaaa…' (102400 characters)`, and a line
# longer than LINE_CHARS keeps its start and its end (a 10 MB string from a sweep file, a
# 100 KB option value or a thousand long column names cannot make a 10 MB line).
VALUE_CHARS = 300  # [characters, as shown] a longer value or word is cut
KEPT_CHARS = 120  # [characters, as shown] of the start of a value that is cut
LINE_CHARS = 2000  # [characters] longest message; a longer one keeps its start and end
LINE_END_CHARS = 500  # [characters] of the end of a message that is cut
_PIECES = re.compile(r"('[^']*'|\"[^\"]*\"|\s+)")  # quoted values, spaces, and words between


def _cut(text: str, quote: str = "") -> str:
    """`text` escaped (`shown`) and quoted; beyond VALUE_CHARS its start and its length."""
    if len(text) <= VALUE_CHARS and len(escaped := shown(text)) <= VALUE_CHARS:
        return f"{quote}{escaped}{quote}"
    head, width = [], 0
    for ch in text:
        ch = shown(ch)
        if width + len(ch) > KEPT_CHARS:
            break
        head.append(ch)
        width += len(ch)
    return f"{quote}{''.join(head)}…{quote} ({len(text)} characters)"


def _one_line(message: str) -> str:
    """The message as one bounded line: line breaks and other control characters escaped
    (a value quoted in it may hold them: `--rho=$'1\\n2'`, a name in a sweep file), every
    long value cut to its start and its length, and the whole line to LINE_CHARS."""
    pieces = []
    for piece in _PIECES.split(str(message)):
        if len(piece) >= 2 and piece[0] == piece[-1] and piece[0] in "'\"":
            pieces.append(_cut(piece[1:-1], piece[0]))
        elif piece:
            pieces.append(_cut(piece))
    line = "".join(pieces)
    if len(line) <= LINE_CHARS:
        return line
    start, end = line[: LINE_CHARS - LINE_END_CHARS], line[-LINE_END_CHARS:]
    return f"{start} … ({len(line) - len(start) - len(end)} characters left out) … {end}"


class _Stream:
    """sys.stdout or sys.stderr while main() runs: the stream's writes, and what composim
    makes of a stream it cannot write.

    Standard output holds the results: when it is closed (`>&-`), or a write to it fails
    (a full disk: `> /dev/full`), the command ends with one line on stderr and exit status
    2 (a closed pipe, `| head`, stays a quiet end, exit 0). Standard error holds lines for
    people: when it is closed or cannot be written, they are dropped, as there is nowhere
    to print them, and the exit status alone tells how the command ended.
    """

    def __init__(self, target, name: str) -> None:
        self.target = target  # the stream, or None: closed at start-up
        self.name = name  # "stdout" or "stderr"
        self.discard = False  # stdout closed for a command that writes nothing there

    def write(self, text: str) -> int:
        if self.target is None or self.discard:
            return self._failed(None, len(text))
        try:
            return self.target.write(text)
        except BrokenPipeError as exc:
            _quiet_exit_flush(self.target)
            if self.name == "stderr":  # `2>&1 | head`: the run goes on, its lines dropped
                return self._failed(exc, len(text))
            raise
        except OSError as exc:
            return self._failed(exc, len(text))

    def flush(self) -> None:
        if self.target is not None and not self.discard:
            try:
                self.target.flush()
            except BrokenPipeError as exc:
                _quiet_exit_flush(self.target)
                if self.name != "stderr":
                    raise
                self._failed(exc, 0)
            except OSError as exc:
                self._failed(exc, 0)

    def _failed(self, exc: OSError | None, n: int) -> int:
        if self.name == "stderr" or self.discard:
            return n  # nowhere to print: dropped
        if exc is None:
            raise UsageError(STDOUT_CLOSED)
        _quiet_exit_flush(self.target)
        raise UsageError(f"cannot write the results to standard output ({exc.strerror})")

    def isatty(self) -> bool:
        return self.target is not None and not self.discard and self.target.isatty()

    def __getattr__(self, name):  # encoding, fileno, buffer, ...: the stream's own
        if self.target is None:
            if name in ("encoding", "closed"):
                return "utf-8" if name == "encoding" else False
            raise AttributeError(name)
        return getattr(self.target, name)


STDOUT_CLOSED = (
    "standard output is closed, and composim writes its results there; redirect it "
    "(> FILE, or > /dev/null to discard them)"
)


def _quiet_exit_flush(stream) -> None:
    """Point the stream's descriptor at /dev/null once a write to it failed: the bytes left
    in its buffer then go nowhere when the interpreter flushes it at exit, instead of
    failing again there ("Exception ignored ...", exit status 120)."""
    try:
        fd = stream.fileno()
        null = os.open(os.devnull, os.O_WRONLY)
    except (OSError, ValueError, AttributeError):  # not a file (a test's buffer)
        return
    try:
        os.dup2(null, fd)
    except OSError:
        pass
    finally:
        os.close(null)


def _fill_closed_descriptors() -> None:
    """Open /dev/null on each of the descriptors 0, 1 and 2 that is closed (`2>&-`), so
    that no file composim opens later (a run directory's file, its lock) takes one of
    them and receives what a library, a worker process or the interpreter writes to
    standard error."""
    for fd, mode in ((0, os.O_RDONLY), (1, os.O_WRONLY), (2, os.O_WRONLY)):
        try:
            os.fstat(fd)
            continue
        except OSError:
            pass
        try:
            null = os.open(os.devnull, mode)
        except OSError:
            return
        if null != fd:
            os.dup2(null, fd)
            os.close(null)


def _wrap_streams() -> tuple:
    """Install the _Stream wrappers of sys.stdout and sys.stderr; returns the originals."""
    original = (sys.stdout, sys.stderr)
    if None in (sys.stdin, sys.stdout, sys.stderr):  # closed at start-up: Python sets None
        _fill_closed_descriptors()
    sys.stdout, sys.stderr = _Stream(sys.stdout, "stdout"), _Stream(sys.stderr, "stderr")
    return original


def _unwrap_streams(original: tuple) -> None:
    """Put back the streams main() found (only where its wrappers are still in place)."""
    if isinstance(sys.stdout, _Stream):
        sys.stdout = original[0]
    if isinstance(sys.stderr, _Stream):
        sys.stderr = original[1]


def _writes_results(args) -> bool:
    """Whether the command writes its results on stdout (`paper` and `audit --example`
    write only files and lines for people)."""
    return not (args.command == "paper" or (args.command == "audit" and args.example is not None))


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
    streams = _wrap_streams()  # a few attribute lookups: before the handlers, so that
    previous = _install_handlers()  # every later moment is covered, and can print
    try:
        status = _main(argv)
    except BaseException as exc:  # an interrupt during the handling of another exception
        if _received is None and not isinstance(exc, KeyboardInterrupt):
            _unwrap_streams(streams)
            raise
        status = _interrupted(exc)
    if _received is not None:  # the process is ending: keep the handlers and the silence
        return EXIT_STATUS[_received]
    if previous is not None:
        for s, handler in previous.items():
            signal.signal(s, handler)
    _unwrap_streams(streams)
    return status


def _main(argv: list[str] | None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help(sys.stderr)
            return 2
        _check_paths(args)
        out = sys.stdout
        if isinstance(out, _Stream) and out.target is None:  # closed at start-up
            if _writes_results(args):
                raise UsageError(STDOUT_CLOSED)
            out.discard = True  # what a library might print there goes nowhere
        status = _command(args.command)(args)
        sys.stdout.flush()  # a write that fails (a full disk) fails here, not at exit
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
    from estimators.registry import PluginError

    if isinstance(exc, UsageError | PluginError):  # a plug-in's fault is the user's to mend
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
