"""Rerun plumbing shared by every recording: deterministic chunks, written atomically.

A recording is first collected as chunks (`ChunkLog`), in logging order, with row ids and
chunk ids that are a function of the recording's id and of that order only: no clock, no
random numbers. They are then written by a fresh `RecordingStream` with a file sink only
(no viewer, no network, no global default stream) to a temporary name in the target's
directory, which is renamed into place once the stream has been flushed and its footer
written. The stream's native threads are released before the function returns, so writing
many recordings in one process does not accumulate threads.

What stays non-deterministic is what rerun-sdk 0.41 sets itself, with no API to set it:
the id of the blueprint store (a random UUID), the ids of the store-info messages
(creation-time TUIDs), and the footer (the file's index of its chunks), in which the SDK
writes the two stores in no fixed order. Every chunk, data and layout, with its ids, and
every byte before the footer apart from those ids, is the same for the same recording
(tests/viz/test_determinism.py); `rerun rrd compare` finds two such files equal.
"""

from __future__ import annotations

import functools
import hashlib
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import Chunk

from sim.errors import UsageError
from sim.io.ownership import check_regular_target
from sim.io.rundir import atomic_write_bytes
from viz.recordings.palette import ALPHA, TRUTH, interface_color

__all__ = [
    "ALPHA_COLOR",
    "FLIP_Y",
    "TRUTH_COLOR",
    "ChunkLog",
    "application_id_of",
    "content_id",
    "entity_name",
    "flip_y_columns",
    "interface_color",
    "step_index",
    "write_recording",
]

TRUTH_COLOR = TRUTH
ALPHA_COLOR = ALPHA
# A 2D view draws y down. Logged on a parent entity ("world", "errors", "plots"), this
# flips its subtree so y points up; values stay in world coordinates. (Boxes2D labels
# ignore the flip in the 0.41 viewer: put labels on points instead.)
FLIP_Y = rr.Transform3D(scale=[1.0, -1.0, 1.0])

ROW_ID = "rerun.controls.RowId"
# The time part of every row id and chunk id: a fixed instant (2026-01-01T00:00:00Z), so
# that the ids order rows by logging order alone.
ID_TIME_NS = 1_767_225_600 * 10**9
_ID_NAMESPACE = uuid.UUID("5b1f7c1e-8d0e-4c1a-9f57-2f0d3c6a9e10")


def entity_name(interface: str) -> str:
    """The entity-path part of an interface: its registry name with ':' written as '_'."""
    return interface.replace(":", "_")


def content_id(kind: str, *parts: object) -> str:
    """A recording id that is a function of what the recording shows.

    The viewer merges files that share an application id and a recording id, so two
    different trials must not share one, and the same trial written twice should.
    """
    digest = hashlib.sha256(repr(parts).encode()).hexdigest()[:16]
    return f"{kind}-{digest}"


def application_id_of(base: str, recording_id: str) -> str:
    """The application id of a recording whose layout is its own: `base` and its digest.

    The viewer keeps one layout per application id: a file opened beside another file of
    the same application id is shown in the first one's layout, whatever its own. Each
    recording here has a layout fitted to its data (titles, bounds, tabs), so each gets an
    application id of its own; the same recording always gets the same one.
    """
    return f"{base}-{recording_id.rsplit('-', 1)[-1][:8]}"


def step_index(steps, t) -> list[rr.TimeColumn]:
    """The `step` (sequence) and `sim_time` (duration, seconds) index of a column batch."""
    return [
        rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64)),
        rr.TimeColumn("sim_time", duration=np.asarray(t, dtype=np.float64)),
    ]


def flip_y_columns(steps, t) -> list:
    """Arguments of `send_columns` for FLIP_Y at every step (for `rerun rrd split`).

    `rerun rrd split` drops static transforms: a subtree flipped only statically comes out
    upside down. One flip per step survives any split on `step` or `sim_time`.
    """
    n = len(steps)
    return [
        step_index(steps, t),
        rr.Transform3D.columns(scale=np.tile([1.0, -1.0, 1.0], (n, 1))),
    ]


class ChunkLog:
    """The chunks of one store, in logging order, with deterministic row and chunk ids.

    It takes the calls a `RecordingStream` takes for logging (`log`, `send_columns`,
    `send_property`, `send_recording_name`, `set_time`), so drawing code (and the
    blueprint's own `_log_to_stream`) can log into it unchanged.

    Args:
        key: Makes the ids of this store distinct from other stores' (its recording id).
    """

    def __init__(self, key: str):
        self.chunks: list[Chunk] = []
        seed = int.from_bytes(hashlib.sha256(key.encode()).digest()[:5], "big")
        self._next = seed << 24  # 2^24 rows and chunks per store before ids could repeat
        self._time: dict[str, rr.TimeColumn] = {}

    def set_time(self, timeline: str, *, sequence: int | None = None, duration=None) -> None:
        """The time of the following non-static `log` calls (one timeline at a time)."""
        if sequence is not None:
            self._time[timeline] = rr.TimeColumn(timeline, sequence=[sequence])
        else:
            self._time[timeline] = rr.TimeColumn(timeline, duration=[duration])

    def log(self, entity: str, *archetypes, static: bool = False) -> None:
        """One row of components (archetypes or lists of component batches)."""
        batches = []
        for item in archetypes:
            batches += (
                item.as_component_batches() if hasattr(item, "as_component_batches") else item
            )
        columns = []
        for b in batches:
            values = b.as_arrow_array()
            one_row = pa.ListArray.from_arrays(_one_row_offsets(len(values)), values)
            columns.append((b.component_descriptor(), one_row))
        indexes = [] if static else list(self._time.values())
        self._add(entity, indexes, columns, 1)

    def send_columns(self, entity: str, indexes, columns) -> None:
        """Many rows at once, as `RecordingStream.send_columns`."""
        arrays = [(c.component_descriptor(), c.as_arrow_array()) for c in columns]
        rows = len(indexes[0].times) if indexes else len(arrays[0][1])
        self._add(entity, indexes, arrays, rows)

    def send_property(self, name: str, values) -> None:
        """A recording property (shown under the recording's properties in the viewer)."""
        self.log(f"/__properties/{name}", values, static=True)

    def send_recording_name(self, name: str) -> None:
        """The name the viewer shows for the recording."""
        self.log("/__properties", rr.archetypes.RecordingInfo(name=name), static=True)

    def _add(self, entity: str, indexes, columns, n: int) -> None:
        """One chunk: a record batch in Rerun's chunk layout, with the next ids."""
        first = self._next
        self._next += n + 1
        ids = np.empty((n, 2), dtype=">u8")  # a TUID: time, then counter, big-endian
        ids[:, 0] = ID_TIME_NS
        ids[:, 1] = np.arange(first, first + n, dtype=np.uint64)
        fields = [_ROW_ID_FIELD]
        arrays = [pa.FixedSizeBinaryArray.from_buffers(_TUID, n, [None, pa.py_buffer(ids)])]
        for column in indexes:
            times = column.times
            fields.append(_index_field(column.timeline, times.type, _ascending(times)))
            arrays.append(times)
        for descriptor, values in columns:
            fields.append(_data_field(descriptor, values.type))
            arrays.append(values)
        metadata = {
            b"sorbet:version": b"0.1.4",
            b"rerun:id": f"chunk_{ID_TIME_NS:016X}{first + n:016X}".encode(),
            b"rerun:entity_path": (entity if entity[0] == "/" else "/" + entity).encode(),
        }
        batch = pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields, metadata=metadata))
        # a batch with its row ids and chunk id is taken as is (ids kept)
        (chunk,) = Chunk.from_record_batch(batch)
        self.chunks.append(chunk)


_TUID = pa.binary(16)


@functools.cache
def _one_row_offsets(n: int) -> pa.Array:
    return pa.array([0, n], type=pa.int32())


def _ascending(times: pa.Array) -> bool:
    """Whether an index column never decreases (read in place: int64 and duration[ns])."""
    if len(times) < 2:
        return True
    values = np.frombuffer(
        times.buffers()[1], dtype=np.int64, count=len(times), offset=8 * times.offset
    )
    return bool(np.all(values[1:] >= values[:-1]))


@functools.cache
def _index_field(timeline: str, kind: pa.DataType, ordered: bool) -> pa.Field:
    metadata = {
        b"rerun:kind": b"index",
        b"rerun:index_name": timeline.encode(),
        b"rerun:is_sorted": b"true" if ordered else b"false",
    }
    return pa.field(timeline, kind, metadata=metadata)


def _data_field(descriptor, kind: pa.DataType) -> pa.Field:
    return _cached_data_field(
        descriptor.component, descriptor.archetype, descriptor.component_type, kind
    )


@functools.cache
def _cached_data_field(component: str, archetype, component_type, kind: pa.DataType) -> pa.Field:
    metadata = {b"rerun:kind": b"data", b"rerun:component": component.encode()}
    if archetype:
        metadata[b"rerun:archetype"] = archetype.encode()
    if component_type:
        metadata[b"rerun:component_type"] = component_type.encode()
    return pa.field(component, kind, metadata=metadata)


_ROW_ID_FIELD = pa.field(
    ROW_ID,
    pa.binary(16),
    nullable=False,
    metadata={
        b"ARROW:extension:name": b"rerun.datatypes.TUID",
        b"ARROW:extension:metadata": b'{"namespace":"row"}',
        b"rerun:kind": b"control",
        b"rerun:is_sorted": b"true",
    },
)


def write_recording(
    path: Path,
    application_id: str,
    log: Callable[[ChunkLog], None],
    blueprint: rrb.Blueprint | None = None,
    *,
    recording_id: str | None = None,
) -> None:
    """Write one recording to `path` atomically, with no viewer and no network.

    Args:
        path: Final .rrd path; missing parent directories are created.
        application_id: Rerun application id (the viewer keeps one layout per id).
        log: Called with a `ChunkLog`; logs everything the recording holds.
        blueprint: Default layout, stored in the file and made active on open.
        recording_id: Recording id (default: from the application id and the file name);
            see `content_id`.

    The recording is encoded in memory, then written as any results file is (a temporary
    file in the same directory, fsync, rename): the SDK never writes to the disk, so a
    full disk is one `OutputError` and leaves nothing behind. On any exception (including
    KeyboardInterrupt) the final path is left as it was.

    Raises:
        UsageError: the directory cannot be created or written, or `path` is not a
            regular file.
        OutputError: the file system did not take the recording (full or read-only).
    """
    path = Path(path)
    recording_id = recording_id or content_id(application_id, path.name)
    check_regular_target(path)  # refused before anything is drawn
    chunks = ChunkLog(recording_id)
    log(chunks)  # everything is drawn before a stream exists
    data = encode_recording(application_id, recording_id, chunks.chunks, blueprint)
    try:
        atomic_write_bytes(path, data)
    except OSError as exc:  # an unwritable place is bad input, not an internal failure
        raise UsageError(f"cannot write recording '{path}' ({exc.strerror})") from None


FLUSH_TIMEOUT_S = 30.0  # [s] a recording of composim's encodes in well under a second
FOOTER = b"RRF2FOOT"  # how a complete recording ends (then 4 bytes of version)


def encode_recording(application_id: str, recording_id: str, chunks, blueprint) -> bytes:
    """The .rrd bytes of `chunks` and the layout `blueprint` (None: no layout)."""
    layout = None if blueprint is None else blueprint_chunks(blueprint, recording_id)
    # send_properties=False: no start time (a wall-clock value) in the file
    stream = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=False)
    try:
        sink = stream.binary_stream()
        stream.send_chunks(chunks)
        if layout is not None:
            # every data message first (they pass through the batcher): a fixed order in
            # the file; active as well as default: the file's layout is its own
            stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
            send_blueprint(stream, application_id, layout)
        stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
        rr.bindings.finalize_deferred_sinks(recording=stream.to_native())  # the footer
        data = sink.read(flush=True, flush_timeout_sec=FLUSH_TIMEOUT_S) or b""
        stream.disconnect()
    finally:
        del stream
        # frees the native threads of streams no longer referenced (2 per stream)
        rr.bindings.flush_and_cleanup_orphaned_recordings()
    if FOOTER not in data[-12:]:
        raise RuntimeError(f"the Rerun SDK encoded recording '{recording_id}' without a footer")
    return data


def blueprint_chunks(blueprint: rrb.Blueprint, key: str) -> list[Chunk]:
    """The blueprint's chunks, with view and container ids that depend on `key` only.

    Rerun gives every view and container a random UUID; here the k-th node of the layout
    tree (depth first) gets the same UUID every time.
    """
    blueprint = blueprint.to_blueprint()
    nodes = []
    if hasattr(blueprint, "root_container"):
        _walk(blueprint.root_container, nodes)
    for k, node in enumerate(nodes):
        node.id = uuid.uuid5(_ID_NAMESPACE, f"{key}/{k}")
    log = ChunkLog(f"{key}/blueprint")
    log.set_time("blueprint", sequence=0)  # as the SDK's own blueprint stream
    blueprint._log_to_stream(log)
    return log.chunks


def _walk(node, out: list) -> None:
    out.append(node)
    for sub in getattr(node, "contents", None) or ():
        if hasattr(sub, "blueprint_path"):
            _walk(sub, out)


def send_blueprint(stream: rr.RecordingStream, application_id: str, chunks: list[Chunk]) -> None:
    """Send blueprint chunks to `stream` (active and default), without a thread leak.

    rerun-sdk 0.41 builds a blueprint in a helper stream that it never closes: two native
    threads (and about a megabyte) stay behind for every blueprint sent, even after
    `flush_and_cleanup_orphaned_recordings`. This is the SDK's own
    `create_in_memory_blueprint`, with the helper stream disconnected once it is sent.
    """
    bindings = rr.bindings
    native = bindings.new_blueprint(
        application_id=application_id,
        make_default=False,
        make_thread_default=False,
        default_enabled=True,
    )
    helper = rr.RecordingStream._from_native(native)
    try:
        # the sink first: chunks buffered before a sink exists come out in no fixed order
        memory = helper.memory_recording()
        helper.send_chunks(chunks)
        bindings.send_blueprint(memory.storage, True, True, recording=stream.to_native())
        del memory
    finally:
        helper.disconnect()
        del helper
