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

An obstacle may instead take its errors from an estimator pipeline (section 11), with
the keys of its pipeline only (an axis with sigma_z 0 is exact), and values that change
from a step on in ``[[obstacle.regime]]`` tables after it; a scene may add the robot's
localisation error, ``[common]``::

    [common]
    phi = 0.9              # AR(1) coefficient per step, in [0, 1)
    sigma = 0.2            # its stationary standard deviation per route axis [m]
    [[obstacle]]
    pipeline = "kalman"    # "injected" (the default: the keys above), "difference", "kalman"
    sigma_z = [0.3, 0.0]   # detection noise, along, across [m] (difference and kalman)
    # window = 5           # difference only: v_hat over this many steps
    q = [0.5, 0.0]         # kalman only: the filter's acceleration noise [m/s^2]
    # q_true = [1.0, 0.0]  # kalman only: the truth's, when not q (a mismatched filter)
    # regime = "clear"     # the name of its own values, when it has no regime tables
    [[obstacle.regime]]
    from_step = 0          # step 0: only names the obstacle's own values
    name = "clear"
    [[obstacle.regime]]
    from_step = 12         # from step 12 on (before robot.max_steps)
    name = "rain"
    sigma_z = [0.6, 0.0]   # what changes: sigma_p, sigma_v, rho (injected), sigma_z (both
                           # pipelines), q, q_true (kalman)

A key left out takes the default of `Robot`, `Obstacle` and `Common` (section 4's
crossing). Every problem is one `UsageError` line naming the file and the key path,
obstacles and their regimes counted from 1 in the order written (``scene two.toml:
obstacle[2].heading: ...``, ``obstacle[1].regime[2].from_step: ...``). The built-in
scenes are the files of `BUILTIN_SCENES_DIR`, one per name (``crossing`` is
`CROSSING_SCENE`); the example pipeline scenes of `BUILTIN_PIPELINES_DIR` load by name
too, but are not among `builtin_scene_names` (the scene study's list). Installed packages
add scenes through entry points in the groups ``composim.scenes`` (among the study's
scenes: `scene_names`) and ``composim.pipelines`` (scenes whose obstacles run estimator
pipelines, beside the examples), each naming the path of a scene file (`SCENES`,
`PIPELINE_SCENES`).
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

from estimators.registry import Registry
from sim.errors import UsageError, shown
from sim.io.rundir import to_toml
from sim.model.scene import (
    MAX_OBSTACLES,
    PIPELINES,
    REGIME_NAME,
    REGIME_VALUES,
    Common,
    Obstacle,
    Regime,
    Robot,
    Scene,
)

BUILTIN_SCENES_DIR = Path(__file__).resolve().parents[2] / "runs" / "scenes"
BUILTIN_PIPELINES_DIR = BUILTIN_SCENES_DIR.parent / "pipelines"  # section 11's examples
FIRST_BUILTIN = "crossing"  # listed first: the paper's scene
SCENE_FILE_MAX_BYTES = 1 << 20  # a scene of MAX_OBSTACLES obstacles with comments: ~30 kB
# tomllib's time grows with the square of a dotted key's parts (8,000 parts: seconds); a
# key of k parts has k - 1 dots, so a file with more dots than this is refused unparsed.
SCENE_FILE_MAX_DOTS = 4096
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")  # a scene's name
SHOWN_CHARS = 60  # longest key or string a message repeats in full
REGIME_HEADER = re.compile(r"[ \t]*\[\[[ \t]*obstacle[ \t]*\.[ \t]*regime[ \t]*\]\]")

NUMBER, INTEGER, PAIR = "a number", "an integer", "a pair [x, y] of numbers"
STRING, REGIMES = "a string", "a regime name or [[obstacle.regime]] tables"
TOP_LEVEL_KEYS = ("name", "robot", "common", "obstacle")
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
    "pipeline": STRING,
    "sigma_z": PAIR,
    "window": INTEGER,
    "q": PAIR,
    "q_true": PAIR,
    "regime": REGIMES,
}
# The keys of [[obstacle]] that only some pipelines have, and the values a regime sets.
PIPELINE_KEYS = {
    "injected": ("sigma_p", "sigma_v", "rho"),
    "difference": ("sigma_z", "window"),
    "kalman": ("sigma_z", "q", "q_true"),
}
REGIME_KEYS = {
    "injected": ("sigma_p", "sigma_v", "rho"),
    "difference": ("sigma_z",),
    "kalman": ("sigma_z", "q", "q_true"),
}
REGIME_TABLE_KEYS = {"from_step": INTEGER, "name": STRING} | dict.fromkeys(REGIME_VALUES, PAIR)
COMMON_KEYS = {"phi": NUMBER, "sigma": NUMBER}
PIPELINE_ONLY = {key for keys in PIPELINE_KEYS.values() for key in keys}


def _scene_files(folder: Path) -> list[Path]:
    try:
        return sorted(p for p in folder.glob("*.toml") if p.is_file())
    except OSError:
        return []


def _plugin_scene(pipelines: bool):
    """The check of a plug-in's scene: a path (str or path-like) of a scene file that
    loads, with estimator pipelines (``composim.pipelines``) or without any
    (``composim.scenes``)."""

    def accept(name: str, value) -> Path:
        if not isinstance(value, str | os.PathLike):
            raise TypeError(f"{value!r} is not the path of a scene file")
        path = Path(os.fspath(value))
        if not path.is_absolute():  # it would depend on each process's working folder
            raise ValueError(
                f"'{shown(path)}' is a relative path; give an absolute one, such as "
                "Path(__file__).parent / 'scene.toml'"
            )
        try:
            scene = _load(path, f"plugin:{name}")
        except UsageError as exc:
            raise ValueError(str(exc)) from None
        if scene.has_pipelines != pipelines:
            group = "composim.scenes" if pipelines else "composim.pipelines"
            what = "has no estimator pipelines" if pipelines else "has estimator pipelines"
            raise ValueError(f"the scene {what}: declare it in {group}")
        return path

    return accept


# The two groups share one namespace (`--scene NAME`): a plug-in of either group may not
# take a name the other's built-ins hold, and a name both groups' plug-ins declare is
# refused when it is asked for (`load_scene`).
_BUILTIN_SCENES = {p.stem: p for p in _scene_files(BUILTIN_SCENES_DIR)}
_BUILTIN_PIPELINES = {p.stem: p for p in _scene_files(BUILTIN_PIPELINES_DIR)}
SCENES = Registry(
    "composim.scenes",
    "scene",
    _plugin_scene(pipelines=False),
    taken=lambda name: "a built-in pipeline scene" if name in _BUILTIN_PIPELINES else None,
)
PIPELINE_SCENES = Registry(
    "composim.pipelines",
    "pipeline scene",
    _plugin_scene(pipelines=True),
    taken=lambda name: "a built-in scene" if name in _BUILTIN_SCENES else None,
)
for _name, _path in _BUILTIN_SCENES.items():
    SCENES.register(_name, _path)
for _name, _path in _BUILTIN_PIPELINES.items():
    PIPELINE_SCENES.register(_name, _path)


def _names(registry: Registry, plugins: bool) -> list[str]:
    return [n for n in registry if registry.is_plugin(n) == plugins]


def builtin_scene_names() -> tuple[str, ...]:
    """The built-in scenes' names: `FIRST_BUILTIN`, then the others sorted."""
    names = _names(SCENES, plugins=False)
    return tuple(sorted(names, key=lambda n: (n != FIRST_BUILTIN, n)))


def scene_names() -> tuple[str, ...]:
    """The scene study's scenes: the built-ins, then the installed plug-ins' (sorted)."""
    return (*builtin_scene_names(), *sorted(_names(SCENES, plugins=True)))


def builtin_pipeline_names() -> tuple[str, ...]:
    """The example pipeline scenes' names (section 11; `BUILTIN_PIPELINES_DIR`), sorted.

    `load_scene` takes them by name like the built-in scenes, after those."""
    return tuple(sorted(_names(PIPELINE_SCENES, plugins=False)))


def pipeline_scene_names() -> tuple[str, ...]:
    """The pipeline scenes by name: the examples, then the installed plug-ins' (sorted)."""
    return (*builtin_pipeline_names(), *sorted(_names(PIPELINE_SCENES, plugins=True)))


def load_scene(text: str) -> Scene:
    """The scene named by `text`: a built-in name, else the path of a scene file.

    The built-ins are the built-in scenes and then the example pipeline scenes. A
    built-in name wins over a file of that name in the working folder (``./NAME`` is the
    file). `Scene.source` is ``built-in:NAME`` or the path as given.

    Raises:
        UsageError: one line: a name that is neither a built-in nor an existing path (the
            built-ins listed), a file that cannot be read (missing, a folder, larger than
            SCENE_FILE_MAX_BYTES, not UTF-8, not TOML), an unknown key, a wrong type or a
            value out of range, naming the file and the key path.
    """
    text = os.fspath(text)
    names, pipelines = scene_names(), pipeline_scene_names()
    name = text.strip()
    held = [r for r in (SCENES, PIPELINE_SCENES) if name in r]
    if len(held) == 2:
        packages = " and ".join(f"'{r.origin(name).package}'" for r in held)
        raise UsageError(f"scene '{shown(name)}' is declared by the plug-ins of {packages}")
    if held:
        registry = held[0]
        kind = "plugin" if registry.is_plugin(name) else "built-in"
        return _load(registry[name], f"{kind}:{name}")
    for registry in (SCENES, PIPELINE_SCENES):
        for problem in registry.problems():
            if problem.name == name:
                raise UsageError(problem.line())
    if not os.path.lexists(text):
        close = difflib.get_close_matches(name, [*names, *pipelines], n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise UsageError(
            f"scene '{shown(text)}' is neither a built-in scene nor an existing file{hint}; "
            f"built-in: {', '.join(names) or 'none found'}; "
            f"pipelines: {', '.join(pipelines) or 'none found'}"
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
        raise UsageError(f"{where}: malformed TOML: {exc}{_toml_hint(text, exc)}") from None
    except ValueError as exc:  # an integer of more digits than Python converts (4,300)
        why = "an integer of more digits than Python reads" if "digits" in str(exc) else exc
        raise UsageError(f"{where}: malformed TOML: {why}") from None
    except (RecursionError, MemoryError):
        raise UsageError(f"{where}: malformed TOML: nested too deeply for a scene") from None


def _toml_hint(text: str, exc: Exception) -> str:
    """What to do about a TOML error that the scene format makes likely: `regime = ...`
    and [[obstacle.regime]] tables in one obstacle (TOML refuses the second `regime`)."""
    at = re.search(r"Cannot overwrite a value \(at line (\d+),", str(exc))
    lines = text.split("\n")
    if at and 1 <= int(at[1]) <= len(lines) and REGIME_HEADER.match(lines[int(at[1]) - 1]):
        return (
            " (an obstacle with [[obstacle.regime]] tables cannot also set regime = ...: name "
            "its own values in a first [[obstacle.regime]] with from_step = 0)"
        )
    return ""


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


def _not_applicable(key: str, pipeline: str) -> str:
    """Why `key` (of [[obstacle]] or a regime) is not one of a `pipeline` obstacle's."""
    if pipeline == "injected":
        if key == "window":
            theirs = "a window is the pipeline 'difference''s"
        elif key in ("q", "q_true"):
            theirs = "acceleration noises are the pipeline 'kalman''s"
        else:
            theirs = "detections feed the pipelines 'difference' and 'kalman'"
        return (
            "does not apply to the pipeline 'injected' (the default), whose errors are "
            f"sigma_p, sigma_v and rho; {theirs} (set pipeline)"
        )
    if key in ("sigma_p", "sigma_v"):
        why = "its errors are what its estimator makes of its detections (noise sigma_z)"
    elif key == "rho":
        why = "the correlation of its errors is what its estimator makes (nor does --rho set it)"
    elif key == "window":
        why = "a Kalman filter weighs all its detections; a window is the pipeline 'difference''s"
    else:
        why = "its obstacle keeps a constant speed; acceleration noises are the pipeline 'kalman''s"
    return f"does not apply to the pipeline '{pipeline}': {why}"


REQUIRED = {  # what an obstacle of a pipeline must set, with an example
    "difference": {"sigma_z": "sigma_z = [0.25, 0.0] (along, across [m]; 0: an exact axis)"},
    "kalman": {
        "sigma_z": "sigma_z = [0.3, 0.0] (along, across [m]; 0: an exact axis)",
        "q": "q = [0.5, 0.0] (the filter's acceleration noise along, across [m/s^2])",
    },
}
REGIME_PATH = re.compile(r"\bobstacle\[(\d+)\]\.regime\[(\d+)\]")


class _SceneReader:
    """The checks of one scene document, each failing with the file and the key path."""

    def __init__(self, where: str) -> None:
        self.where = where
        # obstacle i (from 1): 1 when its first [[obstacle.regime]] is the step-0 table,
        # which is no Regime: the model counts its regimes from the file's second
        self.offsets: dict[int, int] = {}

    def fail(self, label: str, message: str):
        raise UsageError(f"{self.where}: {label}: {message}")

    def scene(self, doc: dict, source: str) -> Scene:
        self.keys("", doc, TOP_LEVEL_KEYS, "the top level")
        robot = self.robot(doc.get("robot", {}))
        common = self.common(doc.get("common"))
        obstacles = self.obstacles(doc.get("obstacle"))
        return self.build(
            Scene,
            "",
            name=self.name(doc),
            robot=robot,
            obstacles=obstacles,
            source=source,
            common=common,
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

    def common(self, table) -> Common | None:
        if table is None:
            return None
        if not isinstance(table, dict):
            self.fail("common", f"expected a table [common], got {_describe(table)}")
        self.keys("common.", table, COMMON_KEYS, "[common]")
        values = {k: self.value(f"common.{k}", COMMON_KEYS[k], v) for k, v in table.items()}
        return self.build(Common, "", **values)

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
        return tuple(self.obstacle(i, table) for i, table in enumerate(tables, start=1))

    def obstacle(self, i: int, table) -> Obstacle:
        label = f"obstacle[{i}]"
        if not isinstance(table, dict):
            self.fail(label, f"expected a table [[obstacle]], got {_describe(table)}")
        self.keys(f"{label}.", table, OBSTACLE_KEYS, "[[obstacle]]")
        pipeline = self.pipeline(f"{label}.pipeline", table.get("pipeline", "injected"))
        for key in table:
            if key in PIPELINE_ONLY and key not in PIPELINE_KEYS[pipeline]:
                self.fail(f"{label}.{key}", _not_applicable(key, pipeline))
        for key, example in REQUIRED.get(pipeline, {}).items():
            if key not in table:
                self.fail(
                    f"{label}.{key}",
                    f"missing: an obstacle of the pipeline '{pipeline}' sets it, as in {example}",
                )
        values = {
            k: self.value(f"{label}.{k}", OBSTACLE_KEYS[k], v)
            for k, v in table.items()
            if k != "regime"
        }
        if "regime" in table:
            values |= self.regimes(i, pipeline, table["regime"])
        return self.build(Obstacle, label, **values)

    def pipeline(self, label: str, value) -> str:
        value = self.value(label, STRING, value)
        if value not in PIPELINES:
            close = difflib.get_close_matches(value, PIPELINES, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            self.fail(
                label, f"{_describe(value)} is not a pipeline{hint}; valid: {', '.join(PIPELINES)}"
            )
        return value

    def regimes(self, i: int, pipeline: str, value) -> dict:
        """An obstacle's `regime` key: the name of its own values (a string), or its
        [[obstacle.regime]] tables, of which a first one from step 0 only names them."""
        label = f"obstacle[{i}].regime"
        if isinstance(value, str):
            return {"regime": value}
        if not isinstance(value, list):
            two = " (each regime a table [[obstacle.regime]], with two brackets)"
            got = _describe(value) + (two if isinstance(value, dict) else "")
            self.fail(label, f"expected {REGIMES}, got {got}")
        out: dict = {}
        regimes, before = [], None
        for k, table in enumerate(value, start=1):
            at = f"{label}[{k}]"
            if not isinstance(table, dict):
                self.fail(at, f"expected a table [[obstacle.regime]], got {_describe(table)}")
            self.keys(f"{at}.", table, REGIME_TABLE_KEYS, "[[obstacle.regime]]")
            for key in table:
                if key in REGIME_VALUES and key not in REGIME_KEYS[pipeline]:
                    self.fail(f"{at}.{key}", _not_applicable(key, pipeline))
            for key, example in (("from_step", "from_step = 12"), ("name", 'name = "rain"')):
                if key not in table:
                    self.fail(
                        f"{at}.{key}", f"missing: a regime sets from_step and name, as in {example}"
                    )
            step = self.value(f"{at}.from_step", INTEGER, table["from_step"])
            name = self.value(f"{at}.name", STRING, table["name"])
            changes = {
                key: self.value(f"{at}.{key}", PAIR, v)
                for key, v in table.items()
                if key in REGIME_VALUES
            }
            if step < 0:
                self.fail(
                    f"{at}.from_step",
                    f"{step} is not a step: a regime starts at a step from 1 on (from_step = 0 "
                    "names the obstacle's own values)",
                )
            if step == 0 and before is not None:
                self.fail(
                    f"{at}.from_step",
                    f"0 is not after the step before it ({before}); regimes are listed in "
                    "increasing step order (from_step = 0, naming the obstacle's own values, "
                    "first)",
                )
            before = step
            if step == 0:
                if changes:
                    key = next(iter(changes))
                    self.fail(
                        f"{at}.{key}",
                        "a regime from step 0 only names the obstacle's own values, which its "
                        f"[[obstacle]] table sets: set {key} there (or start this regime later)",
                    )
                if not REGIME_NAME.fullmatch(name):
                    self.fail(
                        f"{at}.name",
                        f"{_describe(name)} is not a regime name (1 to 32 letters, digits, '.', "
                        "'_' or '-', starting with a letter or digit)",
                    )
                out["regime"] = name
                self.offsets[i] = 1
                continue
            if not changes:
                self.fail(
                    at,
                    f"regime '{_clip(name)}' from step {step} changes nothing: set one of "
                    f"{', '.join(REGIME_KEYS[pipeline])} (what the pipeline '{pipeline}' has)",
                )
            regimes.append(self.build(Regime, at, from_step=step, name=name, **changes))
        out["regimes"] = tuple(regimes)
        return out

    def value(self, label: str, kind: str, value):
        """A TOML value checked against its kind: a float, an int, a string or a pair of
        floats."""
        if kind == PAIR:
            if not isinstance(value, list) or len(value) != 2:
                self.fail(label, f"expected {PAIR}, got {_describe(value)}")
            return tuple(self.value(f"{label}[{i}]", NUMBER, x) for i, x in enumerate(value))
        if kind == STRING:
            if not isinstance(value, str):
                self.fail(label, f"expected {kind}, got {_describe(value)}")
            return value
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
        """`cls(**values)`, its ValueError as one line; `label` (``obstacle[2]``, or
        ``obstacle[2].regime[1]`` for a Regime) replaces the ``obstacle`` (``regime``)
        that the model's messages start with, and a regime is counted as in the file."""
        try:
            return cls(**values)
        except ValueError as exc:
            message = str(exc)
            prefix = "regime" if cls is Regime else "obstacle"
            if label and message.startswith(prefix + "."):
                message = label + message[len(prefix) :]
            if cls is not Regime:  # the model counts regimes without the step-0 table
                message = REGIME_PATH.sub(self.file_regime, message)
            raise UsageError(f"{self.where}: {shown(message)}") from None

    def file_regime(self, match: re.Match) -> str:
        i, j = int(match[1]), int(match[2])
        return f"obstacle[{i}].regime[{j + self.offsets.get(i, 0)}]"


def _plain(obj) -> dict:
    """A dataclass's fields as JSON-able values (pairs as lists, regimes as dicts)."""
    out = {}
    for f in fields(obj):
        value = getattr(obj, f.name)
        if f.name == "regimes":
            value = [_plain(r) for r in value]
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def scene_description(scene: Scene) -> dict:
    """Every field of `scene` as JSON-able values (pairs as lists, an unset value as None,
    an obstacle's regimes as a list of dicts): ``{"name", "source", "robot": {...},
    "obstacles": [{...}, ...], "common": {...} or None}``, for run manifests and configs;
    `scene_from_description` reads it back."""
    return {
        "name": scene.name,
        "source": scene.source,
        "robot": _plain(scene.robot),
        "obstacles": [_plain(o) for o in scene.obstacles],
        "common": None if scene.common is None else _plain(scene.common),
    }


def scene_from_description(description: dict) -> Scene:
    """The scene that `scene_description` described (a description written before section
    11, without its keys, gives their defaults).

    Raises:
        ValueError: a description that does not make a valid scene.
    """
    obstacles = []
    for o in description["obstacles"]:
        regimes = tuple(Regime(**r) for r in o.get("regimes", ()))
        obstacles.append(Obstacle(**{**o, "regimes": regimes}))
    common = description.get("common")
    return Scene(
        name=description["name"],
        source=description["source"],
        robot=Robot(**description["robot"]),
        obstacles=tuple(obstacles),
        common=None if common is None else Common(**common),
    )


def scene_toml(scene: Scene) -> str:
    """`scene` as a scene file: `load_scene` of it gives the same scene (its source aside).

    An obstacle's file has the keys of its pipeline only; a section-10 scene's file has
    none of section 11's keys.

    Raises:
        ValueError: a robot whose goal_tolerance is not the default, or an obstacle with a
            value its pipeline has not (a file cannot set them) that is not the default.
    """
    d = scene_description(scene)
    robot = d["robot"]
    if robot.pop("goal_tolerance") != Robot.goal_tolerance:
        raise ValueError("scene_toml: a scene file cannot set robot.goal_tolerance")
    head = {"name": d["name"], "robot": robot}
    if d["common"] is not None:
        head["common"] = d["common"]
    text = to_toml(head)
    defaults = {f.name: f.default for f in fields(Obstacle)}
    for i, (o, obstacle) in enumerate(zip(d["obstacles"], scene.obstacles, strict=True), 1):
        pipeline, own, regimes = o["pipeline"], o.pop("regime"), o.pop("regimes")
        for key in sorted(PIPELINE_ONLY - set(PIPELINE_KEYS[pipeline])):
            if getattr(obstacle, key) != defaults[key]:
                raise ValueError(
                    f"scene_toml: obstacle[{i}].{key}: a scene file of the pipeline "
                    f"'{pipeline}' cannot set it (it is {getattr(obstacle, key)!r})"
                )
            del o[key]
        if pipeline == defaults["pipeline"]:
            del o["pipeline"]
        if own != defaults["regime"] and not regimes:
            o["regime"] = own
        text += "\n[[obstacle]]\n" + to_toml(o)
        if own != defaults["regime"] and regimes:
            text += "\n[[obstacle.regime]]\n" + to_toml({"from_step": 0, "name": own})
        for r in regimes:
            changes = {k: v for k, v in r.items() if v is not None}
            text += "\n[[obstacle.regime]]\n" + to_toml(changes)
    return text
