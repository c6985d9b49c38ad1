"""The run directory: resolved config, manifest, summaries, per-trial table, figures.

Every file is written under a temporary name and renamed into place. The manifest says
`"status": "incomplete"` from the moment the directory exists until the last file is in
place, so an interrupted run never looks complete.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

from sim.errors import UsageError

MANIFEST = "manifest.json"


def _file_mode() -> int:
    """The mode a plain open() would give a new file (0666 less the umask)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same directory and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _file_mode())  # mkstemp creates 0600; results are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _toml_value(value) -> str:
    if hasattr(value, "item") and not isinstance(value, list | tuple | dict):
        value = value.item()  # NumPy scalars: plain Python values
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _toml_line(key: str, value) -> str:
    # TOML has no null: an unset value is written as a comment, so the file still parses
    return f"# {key} is not set" if value is None else f"{key} = {_toml_value(value)}"


def to_toml(config: dict) -> str:
    """A flat-or-nested dict as TOML (scalars first, then tables, nested tables dotted)."""

    def table(prefix: str, d: dict) -> list[str]:
        lines = [_toml_line(k, v) for k, v in d.items() if not isinstance(v, dict)]
        for k, v in d.items():
            if isinstance(v, dict):
                name = f"{prefix}.{k}" if prefix else k
                lines.append(f"\n[{name}]")
                lines.extend(table(name, v))
        return lines

    return "\n".join(table("", config)) + "\n"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def member_path(root: Path, name: str) -> Path:
    """`root / name` for a file of a run directory, refusing a name that leads outside it.

    File names come from code, but also back from a manifest or a results document, which
    anyone may have edited: an absolute path, a '..' part, a backslash or NUL, or a symbolic
    link inside the directory that leads out of it is refused.

    Raises:
        UsageError: the name does not stay inside `root`.
    """
    text = str(name)
    parts = Path(text).parts
    bad = (
        not text
        or "\x00" in text
        or "\\" in text
        or Path(text).is_absolute()
        or not parts
        or any(part in ("..", "") for part in parts)
    )
    root = Path(root)
    path = root / text
    if not bad:
        real_root = os.path.realpath(root)
        bad = os.path.commonpath([real_root, os.path.realpath(path)]) != real_root
    if bad:
        raise UsageError(f"'{text}' is not a file name inside the run directory '{root}'")
    return path


def check_new_output(path: Path, force: bool, what: str = "run directory") -> None:
    """Refuse to overwrite an existing output unless --force is given."""
    if path.exists() and not force:
        raise UsageError(f"{what} '{path}' already exists (use --force to replace it)")


class RunDirectory:
    """A run directory being written; `finish()` marks it complete."""

    def __init__(self, path: Path, *, command: str, config: dict, force: bool = False):
        from sim import __version__

        self.path = Path(path)
        check_new_output(self.path, force)
        if self.path.exists() and not self.path.is_dir():
            raise UsageError(f"--out '{self.path}' exists and is not a directory")
        not_a_run = not (self.path / MANIFEST).is_file()
        if self.path.is_dir() and any(self.path.iterdir()) and not_a_run:
            raise UsageError(
                f"--out '{self.path}' is a directory that is not a composim run "
                "(no manifest.json): refusing to replace it, even with --force"
            )
        try:
            if self.path.exists():
                shutil.rmtree(self.path)
            self.path.mkdir(parents=True)
        except OSError as exc:
            raise UsageError(
                f"--out '{self.path}': cannot create the directory ({exc.strerror})"
            ) from None
        self.files: list[str] = []
        self.manifest = {
            "status": "incomplete",
            "version": __version__,
            "command": command,
            "argv": sys.argv[1:],
            "seed": config.get("seed"),
            "start_time": _now(),
            "end_time": None,
            "timings_s": {},
            "files": {},
        }
        self._write_manifest()
        self.write_text("config.toml", to_toml(config))

    def _write_manifest(self) -> None:
        atomic_write_text(self.path / MANIFEST, json.dumps(self.manifest, indent=2) + "\n")

    def file(self, name: str) -> Path:
        """Path of a file inside the run directory (parents created; never outside it)."""
        p = member_path(self.path, name)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def add(self, name: str) -> None:
        """Register a file written into the directory by other code (e.g. a recording)."""
        member_path(self.path, name)
        if name not in self.files:
            self.files.append(name)

    def write_text(self, name: str, text: str) -> Path:
        p = self.file(name)
        atomic_write_text(p, text)
        self.add(name)
        return p

    def write_bytes(self, name: str, data: bytes) -> Path:
        p = self.file(name)
        atomic_write_bytes(p, data)
        self.add(name)
        return p

    def write_parquet(self, name: str, table) -> Path:
        import pyarrow.parquet as pq

        p = self.file(name)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent)
        os.close(fd)
        try:
            pq.write_table(table, tmp)
            os.chmod(tmp, _file_mode())
            os.replace(tmp, p)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        self.add(name)
        return p

    def timing(self, stage: str, seconds: float) -> None:
        self.manifest["timings_s"][stage] = round(seconds, 3)

    def finish(self) -> None:
        """Hash every file and mark the run complete."""
        self.manifest["files"] = {n: sha256(member_path(self.path, n)) for n in self.files}
        self.manifest["end_time"] = _now()
        self.manifest["status"] = "complete"
        self._write_manifest()
