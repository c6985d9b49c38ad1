"""Rerun plumbing shared by every recording: headless file streams, written atomically.

A recording is written by a fresh `RecordingStream` with a file sink only (no viewer, no
network, no global default stream) to a temporary name in the target's directory, and
renamed into place once the stream has been flushed and its footer written. The stream's
native threads are released before the function returns, so writing many recordings in
one process does not accumulate threads.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from sim.errors import UsageError
from sim.io.ownership import check_regular_target

# Colours [RGB] per interface kind, shared by every view of every recording.
# Brighter than the figures' palette (viz.figures.paper), which is made for white paper: the
# viewer's background is dark, where the figures' black oracle would vanish.
INTERFACE_COLORS: dict[str, tuple[int, int, int]] = {
    "independence": (230, 75, 60),
    "empirical": (170, 120, 230),
    "oracle": (70, 190, 100),
    "robust": (80, 150, 240),
    "conformal": (40, 200, 210),
    "budget": (210, 160, 60),
}
_FALLBACK_COLORS = [(240, 120, 200), (150, 150, 150), (200, 200, 90)]
TRUTH_COLOR = (235, 235, 235)
# A 2D view draws y down. Logged statically on a parent entity ("world", "errors",
# "plots"), this flips its subtree so y points up; values stay in world coordinates.
# (Boxes2D labels ignore the flip in the 0.41 viewer: put labels on points instead.)
FLIP_Y = rr.Transform3D(scale=[1.0, -1.0, 1.0])
ALPHA_COLOR = (160, 160, 160)


def entity_name(interface: str) -> str:
    """The entity-path part of an interface: its registry name with ':' written as '_'."""
    return interface.replace(":", "_")


def interface_color(interface: str, i: int = 0) -> tuple[int, int, int]:
    """Display colour of an interface (by kind, so budget:0.3 and budget:0.7 share one)."""
    kind = interface.partition(":")[0]
    return INTERFACE_COLORS.get(kind, _FALLBACK_COLORS[i % len(_FALLBACK_COLORS)])


def step_index(steps, t) -> list[rr.TimeColumn]:
    """The `step` (sequence) and `sim_time` (duration, seconds) index of a column batch."""
    return [
        rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64)),
        rr.TimeColumn("sim_time", duration=np.asarray(t, dtype=np.float64)),
    ]


def write_recording(
    path: Path,
    application_id: str,
    log: Callable[[rr.RecordingStream], None],
    blueprint: rrb.Blueprint | None = None,
) -> None:
    """Write one recording to `path` atomically, with no viewer and no network.

    Args:
        path: Final .rrd path; missing parent directories are created.
        application_id: Rerun application id (the viewer keeps one layout per id).
        log: Called with the open stream; logs everything the recording holds.
        blueprint: Default layout, stored in the file and made active on open.

    On any exception (including KeyboardInterrupt) the temporary file is removed and the
    final path is left as it was: an interrupted write never looks complete.

    Raises:
        UsageError: the directory cannot be created or written, the file system did not
            take the recording (full or read-only), or `path` is not a regular file.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    except OSError as exc:  # an unwritable place is bad input, not an internal failure
        raise UsageError(f"cannot write recording '{path}' ({exc.strerror})") from None
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file the usual mode
        try:
            _write_stream(tmp, application_id, log, blueprint)
        except RuntimeError as exc:
            # A file sink stopped on a failed write: this one's, or an earlier recording's
            # (the SDK raises that again at every later cleanup); the file tells which.
            if "File-writer" not in str(exc):
                raise
        if not _has_footer(tmp):  # the sink logs a failed write, but need not raise
            raise _refused(path, tmp)
        check_regular_target(path)  # never renamed over a link, a device or a FIFO
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


FOOTER = b"RRF2FOOT"  # how a complete recording file ends (then 4 bytes of version)


def _has_footer(tmp: str) -> bool:
    with open(tmp, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(f.tell() - 12, 0))
        return FOOTER in f.read()


def _refused(path: Path, tmp: str) -> UsageError:
    """The one-line error of a recording the file system did not take in full."""
    try:
        read_only = bool(os.statvfs(tmp).f_flag & os.ST_RDONLY)
    except OSError:
        read_only = False
    reason = "read-only file system" if read_only else "no space left on device, or a quota"
    return UsageError(
        f"cannot write recording '{path}' ({reason}); no partial file is left (a run "
        "directory stays marked incomplete): make room, then run again"
    )


def send_blueprint(stream: rr.RecordingStream, application_id: str, blueprint) -> None:
    """`stream.send_blueprint(blueprint)` (active and default) without its thread leak.

    rerun-sdk 0.41 builds the blueprint in a helper stream that it never closes: two native
    threads (and about a megabyte) stay behind for every blueprint sent, even after
    `flush_and_cleanup_orphaned_recordings`. This is the SDK's own
    `create_in_memory_blueprint`, with the helper stream disconnected once it is sent.
    """
    bindings = rr.bindings
    try:
        native = bindings.new_blueprint(
            application_id=application_id,
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
        )
        helper = rr.RecordingStream._from_native(native)
        log_to_stream = blueprint.to_blueprint()._log_to_stream
    except AttributeError:  # a different SDK layout: accept the leak rather than fail
        stream.send_blueprint(blueprint, make_active=True, make_default=True)
        return
    try:
        helper.set_time("blueprint", sequence=0)
        log_to_stream(helper)
        memory = helper.memory_recording()
        bindings.send_blueprint(memory.storage, True, True, recording=stream.to_native())
        del memory
    finally:
        helper.disconnect()
        del helper


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_stream(tmp: str, application_id: str, log, blueprint) -> None:
    stream = rr.RecordingStream(application_id)
    try:
        stream.save(tmp)
        # send_columns adds no wall-clock timeline; keep the few log() calls alike.
        stream.set_log_time_enabled(False)
        with stream:  # on exit: flush, then finalise the file sink (writes the footer)
            log(stream)
            if blueprint is not None:
                # active as well as default: each file's layout matches its own entities
                send_blueprint(stream, application_id, blueprint)
    except BaseException:
        # a sink that failed (a full disk) would stay among the streams the SDK flushes,
        # and fail every later write in this process: detach it first
        with contextlib.suppress(Exception):
            stream.disconnect()
        raise
    finally:
        del stream
        # frees the native threads of streams no longer referenced (2 per stream)
        rr.bindings.flush_and_cleanup_orphaned_recordings()
