import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest


def _run_cli(*args, timeout=300):
    proc = subprocess.run(
        [sys.executable, "-m", "sim.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return proc.returncode, proc.stdout, proc.stderr


@pytest.fixture
def cli():
    """Run `composim` in a subprocess: returns (exit status, stdout, stderr)."""

    def run(*args, timeout=300):
        return _run_cli(*args, timeout=timeout)

    return run


@pytest.fixture
def cli_here(capsys):
    """Run `composim` in this process: returns (exit status, stdout, stderr), as `cli`
    does, without an interpreter's start-up (for checks that need no process of their own)."""
    import signal

    from sim.cli import main

    def run(*args):
        handler = signal.getsignal(signal.SIGTERM)
        try:
            status = main([str(a) for a in args])
        finally:
            signal.signal(signal.SIGTERM, handler)
        out, err = capsys.readouterr()
        return status, out, err

    return run


def _assert_usage_error(status, out, err):
    """Exit 2, exactly one stderr line starting `composim: error: `, no traceback, no stdout."""
    assert status == 2, err
    assert err.startswith("composim: error: "), err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert "Traceback" not in err
    assert out == ""


@pytest.fixture
def assert_usage_error():
    """The check of a refused command's (status, stdout, stderr), as `cli_here` returns
    them: exit 2, one `composim: error:` line, no traceback, nothing on stdout."""
    return _assert_usage_error


@pytest.fixture(scope="session")
def cli_many():
    """Run many `composim` invocations, a few subprocesses at a time.

    Takes a list of argument tuples; returns their (exit status, stdout, stderr) in order.
    """

    def run_all(arg_lists, timeout=300, workers=4):
        with ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(lambda args: _run_cli(*args, timeout=timeout), arg_lists))

    return run_all


# The longest test files (about 10-50 s each, measured with --durations=0), longest first.
# With one process per core (`make test`), the file that starts last ends the run: these
# start first, the many short files fill in after them. Only the order of files changes.
LONGEST_FILES = (
    "test_reliability.py",
    "test_sweep.py",
    "test_closedloop.py",
    "test_paper.py",
    "test_recordings.py",
    "test_readme.py",
    "test_compiled.py",
    "test_audit.py",
    "test_hostile.py",
    "test_extensions.py",
    "test_data_safety.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: within a file
