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


@pytest.fixture(scope="session")
def cli_many():
    """Run many `composim` invocations, a few subprocesses at a time.

    Takes a list of argument tuples; returns their (exit status, stdout, stderr) in order.
    """

    def run_all(arg_lists, timeout=300, workers=4):
        with ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(lambda args: _run_cli(*args, timeout=timeout), arg_lists))

    return run_all
