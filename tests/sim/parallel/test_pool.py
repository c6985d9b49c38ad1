"""The worker pool's signal policy: workers die with their driver, whatever ends it."""

from __future__ import annotations

import multiprocessing
import sys

import pytest

from sim.parallel.pool import parent_death_signal, process_pool

LINUX = sys.platform.startswith("linux")


@pytest.mark.skipif(not LINUX, reason="PR_SET_PDEATHSIG is Linux's")
@pytest.mark.parametrize("method", ["fork", "forkserver"])
@pytest.mark.signals
def test_workers_are_killed_by_the_kernel_when_their_parent_ends(method):
    """Each worker asks for SIGKILL at its parent's death (the driver for a fork, the
    forkserver, which ends with the driver, otherwise)."""
    with process_pool(2, multiprocessing.get_context(method)) as pool:
        signals = {pool.submit(parent_death_signal).result() for _ in range(4)}
    assert signals == {9}
