import subprocess
import sys

import pytest


@pytest.fixture
def cli():
    """Run `composim` in a subprocess: returns (exit status, stdout, stderr)."""

    def run(*args, timeout=300):
        proc = subprocess.run(
            [sys.executable, "-m", "sim.cli", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        return proc.returncode, proc.stdout, proc.stderr

    return run
