"""Scene files: a scene (SPEC section 10) read from a TOML file or named by a built-in.

A scene file has a top-level ``name``, a ``[robot]`` table and one ``[[obstacle]]`` table
per obstacle::

    name = "two-lanes"
    [robot]
    start = [-3.0, 0.0]    # [m]
    goal = [3.0, 0.0]
    speed = 1.0            # [m/s]
    dt = 0.2               # [s]
    max_steps = 150
    radius = 0.5           # conflict radius r [m]
    commit = 0.3           # past a crossing by this much, the robot no longer stops for it [m]
    w = 0.15               # box half-width [m]
    [[obstacle]]
    at = 2.0               # where its lane crosses the route: arc length from start [m]
    heading = 90.0         # lane angle, counterclockwise from the route's direction [deg]
    start = [-4.0, -0.5]   # start offset along its lane ~ U[a, b] (negative: before) [m]
    speed = [0.5, 1.0]     # ~ U[c, d] [m/s]
    w = 0.15               # box half-width [m]
    sigma_p = [0.30, 0.0]  # along, across [m]
    sigma_v = [0.20, 0.0]  # along, across [m/s]
    # rho = [0.9, 0.0]     # along, across; when absent both come from the condition's rho

A key left out takes the default of `Robot` and `Obstacle` (section 4's crossing). Every
problem is one `UsageError` line naming the file and the key path, obstacles counted from
1 in the order written (``scene two.toml: obstacle[2].heading: ...``). The built-in scenes
are the files of `BUILTIN_SCENES_DIR`, one per name (``crossing`` is `CROSSING_SCENE`).
"""

from __future__ import annotations

import codecs
import difflib
import errno
import os
import re
import stat
import tomllib
from dataclasses import fields
from pathlib import Path

from sim.errors import UsageError, shown
from sim.io.rundir import to_toml
from sim.model.scene import MAX_OBSTACLES, Obstacle, Robot, Scene

BUILTIN_SCENES_DIR = Path(__file__).resolve().parents[2] / "runs" / "scenes"
FIRST_BUILTIN = "crossing"  # listed first: the paper's scene
SCENE_FILE_MAX_BYTES = 1 << 20  # a scene of MAX_OBSTACLES obstacles with comments: ~30 kB
# tomllib's time grows with the square of a dotted key's parts (8,000 parts: seconds); a
# key of k parts has k - 1 dots, so a file with more dots than this is refused unparsed.
SCENE_FILE_MAX_DOTS = 4096
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")  # a scene's name
SHOWN_CHARS = 60  # longest key or string a message repeats in full

NUMBER, INTEGER, PAIR = "a number", "an integer", "a pair [x, y] of numbers"
TOP_LEVEL_KEYS = ("name", "robot", "obstacle")
ROBOT_KEYS = {
    "start": PAIR,
    "goal": PAIR,
    "speed": NUMBER,
    "dt": NUMBER,
    "max_steps": INTEGER,
    "radius": NUMBER,
    "commit": NUMBER,
    "w": NUMBER,
}
OBSTACLE_KEYS = {
    "at": NUMBER,
    "heading": NUMBER,
    "start": PAIR,
    "speed": PAIR,
    "w": NUMBER,
    "sigma_p": PAIR,
    "sigma_v": PAIR,
    "rho": PAIR,
}


def builtin_scene_names() -> tuple[str, ...]:
    """The built-in scenes' names: `FIRST_BUILTIN`, then the others sorted."""
    try:
        names = [p.stem for p in BUILTIN_SCENES_DIR.glob("*.toml") if p.is_file()]
    except OSError:
        names = []
    return tuple(sorted(names, key=lambda n: (n != FIRST_BUILTIN, n)))


def load_scene(text: str) -> Scene:
    """The scene named by `text`: a built-in name, else the path of a scene file.

    A built-in name wins over a file of that name in the working folder (``./NAME`` is
    the file). `Scene.source` is ``built-in:NAME`` or the path as given.

    Raises:
        UsageError: one line: a name that is neither a built-in nor an existing path (the
            built-ins listed), a file that cannot be read (missing, a folder, larger than
            SCENE_FILE_MAX_BYTES, not UTF-8, not TOML), an unknown key, a wrong type or a
            value out of range, naming the file and the key path.
    """
    text = os.fspath(text)
    names = builtin_scene_names()
    if text.strip() in names:
        name = text.strip()
        return _load(BUILTIN_SCENES_DIR / f"{name}.toml", f"built-in:{name}")
    if not os.path.lexists(text):
        close = difflib.get_close_matches(text.strip(), names, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise UsageError(
            f"scene '{shown(text)}' is neither a built-in scene nor an existing file{hint}; "
            f"built-in: {', '.join(names) or 'none found'}"
        )
    return _load(Path(text), text)


def _load(path: Path, source: str) -> Scene:
    where = f"scene {shown(str(path))}"
    doc = _parse(where, _read(where, path))
    return _SceneReader(where).scene(doc, source)


def _read(where: str, path: Path) -> str:
    """The text of a scene file: a regular file (through links) of at most
    SCENE_FILE_MAX_BYTES of UTF-8 (a leading byte-order mark dropped)."""
    try:
        info = os.stat(path)
        if not stat.S_ISREG(info.st_mode):
            kind = "a folder" if stat.S_ISDIR(info.st_mode) else "a FIFO, device or socket"
            raise UsageError(f"{where}: not a scene file: it is {kind}")
        if info.st_size > SCENE_FILE_MAX_BYTES:
            raise UsageError(
                f"{where}: {info.st_size:,} bytes, more than a scene file's "
                f"{SCENE_FILE_MAX_BYTES:,}"
            )
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise UsageError(f"{where}: not a scene file: it was replaced by another kind")
            data = f.read(SCENE_FILE_MAX_BYTES + 1)
    except OSError as exc:
        raise UsageError(f"{where}: {_why_unreadable(path, exc)}") from None
    if len(data) > SCENE_FILE_MAX_BYTES:
        raise UsageError(f"{where}: more than a scene file's {SCENE_FILE_MAX_BYTES:,} bytes")
    data = data.removeprefix(codecs.BOM_UTF8)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UsageError(f"{where}: not UTF-8 text (byte {exc.start:,})") from None


def _why_unreadable(path: Path, exc: OSError) -> str:
    if exc.errno == errno.ENOENT and os.path.islink(path):
        return f"a symbolic link to '{shown(os.readlink(path))}', which does not exist"
    reasons = {
        errno.ENOENT: "the file does not exist",
        errno.ELOOP: "a symbolic link loop (its links never reach a file)",
        errno.ENOTDIR: "a part of the path is not a folder",
    }
    return reasons.get(exc.errno, f"cannot read it ({exc.strerror or exc})")


def _parse(where: str, text: str) -> dict:
    dots = text.count(".")
    if dots > SCENE_FILE_MAX_DOTS:
        raise UsageError(
            f"{where}: {dots:,} '.' characters, more than a scene file's "
            f"{SCENE_FILE_MAX_DOTS:,} (a dotted key of thousands of parts?)"
        )
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{where}: malformed TOML: {exc}") from None
    except ValueError as exc:  # an integer of more digits than Python converts (4,300)
        why = "an integer of more digits than Python reads" if "digits" in str(exc) else exc
        raise UsageError(f"{where}: malformed TOML: {why}") from None
    except (RecursionError, MemoryError):
        raise UsageError(f"{where}: malformed TOML: nested too deeply for a scene") from None


def _clip(text: str) -> str:
    """`text` safe for one line of a message, cut to SHOWN_CHARS characters."""
    text = shown(text)
    return text if len(text) <= SHOWN_CHARS else text[: SHOWN_CHARS - 3] + "..."


def _describe(value) -> str:
    """A TOML value as a message shows it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return (
            str(value) if value.bit_length() <= 64 else f"an integer of {value.bit_length()} bits"
        )
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return f"'{_clip(value)}'"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    return f"a {type(value).__name__}"  # dates and times


class _SceneReader:
    """The checks of one scene document, each failing with the file and the key path."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, label: str, message: str):
        raise UsageError(f"{self.where}: {label}: {message}")

    def scene(self, doc: dict, source: str) -> Scene:
        self.keys("", doc, TOP_LEVEL_KEYS, "the top level")
        robot = self.robot(doc.get("robot", {}))
        obstacles = self.obstacles(doc.get("obstacle"))
        return self.build(
            Scene, "", name=self.name(doc), robot=robot, obstacles=obstacles, source=source
        )

    def keys(self, prefix: str, table: dict, valid, whose: str) -> None:
        """Refuse a key of `table` not in `valid`, with the closest valid key."""
        for key in table:
            if key not in valid:
                close = difflib.get_close_matches(key, list(valid), n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                self.fail(
                    f"{prefix}{_clip(key)}",
                    f"unknown key{hint}; valid keys of {whose}: {', '.join(valid)}",
                )

    def name(self, doc: dict) -> str:
        if "name" not in doc:
            self.fail("name", 'missing: a scene file names its scene, as in name = "my-scene"')
        name = doc["name"]
        if not isinstance(name, str):
            self.fail("name", f"expected a string, got {_describe(name)}")
        if not NAME.fullmatch(name):
            self.fail(
                "name",
                f"{_describe(name)} is not a scene name (1 to 64 letters, digits, '.', '_' "
                "or '-', starting with a letter or digit)",
            )
        return name

    def robot(self, table) -> Robot:
        if not isinstance(table, dict):
            self.fail("robot", f"expected a table [robot], got {_describe(table)}")
        self.keys("robot.", table, ROBOT_KEYS, "[robot]")
        values = {k: self.value(f"robot.{k}", ROBOT_KEYS[k], v) for k, v in table.items()}
        return self.build(Robot, "", **values)

    def obstacles(self, tables) -> tuple[Obstacle, ...]:
        if tables is None or tables == []:
            self.fail("obstacle", "no [[obstacle]] table: a scene has at least one obstacle")
        if not isinstance(tables, list):
            self.fail(
                "obstacle",
                f"expected [[obstacle]] tables, got {_describe(tables)} (each obstacle is "
                "a table [[obstacle]], with two brackets)",
            )
        if len(tables) > MAX_OBSTACLES:
            self.fail("obstacle", f"{len(tables)} obstacles, more than a scene's {MAX_OBSTACLES}")
        out = []
        for i, table in enumerate(tables, start=1):
            label = f"obstacle[{i}]"
            if not isinstance(table, dict):
                self.fail(label, f"expected a table [[obstacle]], got {_describe(table)}")
            self.keys(f"{label}.", table, OBSTACLE_KEYS, "[[obstacle]]")
            values = {k: self.value(f"{label}.{k}", OBSTACLE_KEYS[k], v) for k, v in table.items()}
            out.append(self.build(Obstacle, label, **values))
        return tuple(out)

    def value(self, label: str, kind: str, value):
        """A TOML value checked against its kind: a float, an int or a pair of floats."""
        if kind == PAIR:
            if not isinstance(value, list) or len(value) != 2:
                self.fail(label, f"expected {PAIR}, got {_describe(value)}")
            return tuple(self.value(f"{label}[{i}]", NUMBER, x) for i, x in enumerate(value))
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(label, f"expected {kind}, got {_describe(value)}")
        if kind == INTEGER:
            if not isinstance(value, int):
                self.fail(label, f"expected {kind}, got {_describe(value)}")
            if value.bit_length() > 64:
                self.fail(label, f"{_describe(value)} is outside every valid range")
            return value
        try:
            number = float(value)
        except OverflowError:
            self.fail(label, f"{_describe(value)} is outside every valid range")
        if number - number != 0.0:
            self.fail(label, f"{_describe(value)} is not a finite number")
        return number

    def build(self, cls, label: str, **values):
        """`cls(**values)`, its ValueError as one line; `label` (``obstacle[2]``) replaces
        the ``obstacle`` that an Obstacle's messages start with."""
        try:
            return cls(**values)
        except ValueError as exc:
            message = str(exc)
            if label and message.startswith("obstacle."):
                message = label + message[len("obstacle") :]
            raise UsageError(f"{self.where}: {shown(message)}") from None


def scene_description(scene: Scene) -> dict:
    """Every field of `scene` as JSON-able values (pairs as lists, an unset rho as None):
    ``{"name", "source", "robot": {...}, "obstacles": [{...}, ...]}``, for run manifests
    and configs; `scene_from_description` reads it back."""

    def plain(obj) -> dict:
        out = {}
        for f in fields(obj):
            value = getattr(obj, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    return {
        "name": scene.name,
        "source": scene.source,
        "robot": plain(scene.robot),
        "obstacles": [plain(o) for o in scene.obstacles],
    }


def scene_from_description(description: dict) -> Scene:
    """The scene that `scene_description` described.

    Raises:
        ValueError: a description that does not make a valid scene.
    """
    return Scene(
        name=description["name"],
        source=description["source"],
        robot=Robot(**description["robot"]),
        obstacles=tuple(Obstacle(**o) for o in description["obstacles"]),
    )


def scene_toml(scene: Scene) -> str:
    """`scene` as a scene file: `load_scene` of it gives the same scene (its source aside).

    Raises:
        ValueError: a robot whose goal_tolerance is not the default (files do not set it).
    """
    d = scene_description(scene)
    robot = d["robot"]
    if robot.pop("goal_tolerance") != Robot.goal_tolerance:
        raise ValueError("scene_toml: a scene file cannot set robot.goal_tolerance")
    text = to_toml({"name": d["name"], "robot": robot})
    for o in d["obstacles"]:
        text += "\n[[obstacle]]\n" + to_toml(o)
    return text
