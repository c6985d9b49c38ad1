"""Recordings are data: the same inputs give the same chunks, ids and order, byte for byte
outside what rerun-sdk 0.41 fills in itself.

What is compared, and why not the whole file: every chunk of both stores (the data and
the default layout), with its row ids, chunk id and Arrow payload, in file order, and the
recording id, are identical; so is every byte of the file up to its footer, except (1) the
ids of the store-info messages and of the blueprint's activation command (creation-time
TUIDs) and (2) the
blueprint store's id (a random UUID the SDK gives every blueprint, with no API to set it).
The footer, an index of the file's chunks, differs: the SDK writes its two stores in no
fixed order (and so its length can differ by a few dozen bytes). `rerun rrd compare`
finds the files equal.
"""

from __future__ import annotations

import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from estimators.interfaces import PAPER_INTERFACES
from sim.experiments.closedloop import ClosedLoopConfig, closedloop_document, run_closedloop
from sim.experiments.openloop import OpenLoopConfig, run_openloop
from sim.experiments.trial import TrialConfig, replay_trial
from viz.recordings.batch import record_closedloop, record_openloop
from viz.recordings.trial import record_trial

RERUN = Path(sys.executable).parent / "rerun"
BLUEPRINT_ID = re.compile(rb"rec_[0-9a-f]{32}")
# A message's id, a TUID (two fixed64: time, then counter) in the envelope of a store-info
# message (field 1) or of the blueprint's activation command (field 6).
MESSAGE_ID = re.compile(rb"[\n2]\x12\t[\s\S]{8}\x11[\s\S]{8}")


def _chunks(path: Path) -> list[tuple]:
    """(store kind, store id, entity, chunk id, record batch) of every chunk, in file order."""
    reader = rr.chunk.RrdReader(str(path))
    out = []
    for store in reader.recordings() + reader.blueprints():
        for chunk in reader.stream(store=store):
            out.append((store.kind, chunk.entity_path, chunk.id, chunk.to_record_batch()))
    return out


def _footer_start(data: bytes) -> int:
    """Where the footer begins: the stream footer's last 32 bytes point at it."""
    start, _length = struct.unpack("<QQ", bytes(data[-32:-16]))
    return int(start) - 16  # minus its message header (kind and length, u64 each)


def _writers():
    replay = replay_trial(TrialConfig(index=40, rho=0.9, interfaces=tuple(PAPER_INTERFACES)))
    closed = ClosedLoopConfig(rho=(-0.9, 0.9), alpha=(0.01, 0.05), trials=200)
    closed_rows = closedloop_document(closed, run_closedloop(closed))["rows"]
    opened = OpenLoopConfig(rho=(-0.9, 0.0, 0.9), samples=2000)
    open_rows = run_openloop(opened)
    return {
        "trial": lambda path: record_trial(path, replay),
        "closedloop": lambda path: record_closedloop(path, closed, closed_rows),
        "openloop": lambda path: record_openloop(path, opened, open_rows),
    }


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """Each kind of recording written twice from the same inputs: {kind: (path, path)}."""
    out = {}
    for kind, write in _writers().items():
        pair = []
        for k in (1, 2):
            path = tmp_path_factory.mktemp(f"{kind}{k}") / f"{kind}.rrd"
            write(path)
            pair.append(path)
        out[kind] = tuple(pair)
    return out


@pytest.mark.parametrize("kind", ["trial", "closedloop", "openloop"])
def test_the_same_inputs_give_the_same_chunks_ids_and_order(written, kind):
    a, b = written[kind]
    first, second = _chunks(a), _chunks(b)
    assert len(first) == len(second) > 10
    for (kind_a, entity_a, id_a, batch_a), (kind_b, entity_b, id_b, batch_b) in zip(
        first, second, strict=True
    ):
        assert (kind_a, entity_a, id_a) == (kind_b, entity_b, id_b)
        assert batch_a.equals(batch_b), entity_a  # row ids included
        assert batch_a.schema.metadata == batch_b.schema.metadata, entity_a
    reader_a, reader_b = rr.chunk.RrdReader(str(a)), rr.chunk.RrdReader(str(b))
    for store in ("recording_id", "application_id"):
        assert getattr(reader_a.recordings()[0], store) == getattr(reader_b.recordings()[0], store)


@pytest.mark.parametrize("kind", ["trial", "closedloop", "openloop"])
def test_the_bytes_differ_only_where_the_sdk_chooses(written, kind):
    a, b = (bytearray(p.read_bytes()) for p in written[kind])
    footer = _footer_start(a)
    assert _footer_start(b) == footer  # everything before the footer has the same length
    for data in (a, b):
        for match in BLUEPRINT_ID.finditer(bytes(data)):
            data[match.start() : match.end()] = b"rec_" + b"0" * 32
    a, b = (np.frombuffer(bytes(data[:footer]), np.uint8) for data in (a, b))
    differ = np.flatnonzero(a != b)
    # what differs lies in message ids, at the same offsets in both files
    ids = {m.start() for m in MESSAGE_ID.finditer(a.tobytes())}
    ids &= {m.start() for m in MESSAGE_ID.finditer(b.tobytes())}
    windows = sorted({start for start in ids for p in differ if start <= p < start + 20})
    outside = [p for p in differ if not any(w <= p < w + 20 for w in windows)]
    assert not outside, outside[:10]
    assert len(windows) <= 8  # store infos (recording, blueprint) and the activation
    proc = subprocess.run(
        [str(RERUN), "rrd", "compare", str(written[kind][0]), str(written[kind][1])],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr


def test_no_wall_clock_time_is_written(written):
    for pair in written.values():
        reader = rr.chunk.RrdReader(str(pair[0]))
        for store in reader.recordings() + reader.blueprints():
            for chunk in reader.stream(store=store):
                names = chunk.to_record_batch().schema.names
                assert "log_time" not in names and "log_tick" not in names, chunk.entity_path
                assert "RecordingInfo:start_time" not in names


def test_different_trials_get_different_ids(tmp_path):
    stores = []
    for index in (40, 41):
        replay = replay_trial(TrialConfig(index=index, rho=0.9, interfaces=("oracle",)))
        record_trial(tmp_path / f"t{index}.rrd", replay)
        stores.append(rr.chunk.RrdReader(str(tmp_path / f"t{index}.rrd")).recordings()[0])
    # the viewer merges files that share both ids, and shows every file of one
    # application id in the layout of the first one opened
    assert stores[0].recording_id != stores[1].recording_id
    assert stores[0].application_id != stores[1].application_id
    assert all(s.application_id.startswith("composim_trial-") for s in stores)
