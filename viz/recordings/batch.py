"""Rerun recordings of batch statistics: closed-loop and open-loop rows against rho.

The entry points the command line calls; the recordings themselves are described in
viz.recordings.closedloop and viz.recordings.openloop, what they share in
viz.recordings.batch_common.
"""

from __future__ import annotations

from viz.recordings.batch_common import markdown_table, value_timeline
from viz.recordings.closedloop import (
    CLOSEDLOOP_APPLICATION_ID,
    CLOSEDLOOP_STATS,
    record_closedloop,
)
from viz.recordings.openloop import OPENLOOP_APPLICATION_ID, OPENLOOP_STATS, record_openloop

__all__ = [
    "CLOSEDLOOP_APPLICATION_ID",
    "CLOSEDLOOP_STATS",
    "OPENLOOP_APPLICATION_ID",
    "OPENLOOP_STATS",
    "markdown_table",
    "record_closedloop",
    "record_openloop",
    "value_timeline",
]
