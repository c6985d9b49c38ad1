"""Scene files: the built-in scenes, the paper's crossing as a file, and bad files refused
in one line that names the file and the key."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import pytest

from sim.errors import UsageError
from sim.model import scenefile
from sim.model.scene import CROSSING_SCENE, MAX_OBSTACLES, Obstacle, Robot, Scene
from sim.model.scenefile import (
    BUILTIN_SCENES_DIR,
    builtin_scene_names,
    load_scene,
    scene_description,
    scene_from_description,
    scene_toml,
)

REQUIRED_BUILTINS = {"crossing", "two-lanes", "diagonal", "crosswalk", "intersection"}
OBSTACLE = "[[obstacle]]\n"  # every key at its default
NAME = 'name = "t"\n'


def scene_text(robot: str = "", obstacles=(OBSTACLE,), name: str = NAME, top: str = "") -> str:
    """A scene file: `name` and `top` lines, a [robot] table of `robot`, the obstacles."""
    head = name + top + ("[robot]\n" + robot if robot else "")
    return head + "".join(obstacles)


def obstacle(body: str) -> str:
    return OBSTACLE + body


def load_text(tmp_path: Path, text: str | bytes, name: str = "bad.toml") -> Scene:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return load_scene(str(path))


def refused(call) -> str:
    """The one-line message of the UsageError that `call()` raises."""
    with pytest.raises(UsageError) as info:
        call()
    message = str(info.value)
    assert "\n" not in message and "\r" not in message, message
    return message


# ---- built-in scenes -------------------------------------------------------------------


def test_builtin_names_crossing_first_then_sorted():
    names = builtin_scene_names()
    assert names[0] == "crossing"
    assert list(names[1:]) == sorted(names[1:])
    assert set(names) >= REQUIRED_BUILTINS
    assert {p.stem for p in BUILTIN_SCENES_DIR.glob("*.toml")} == set(names)


@pytest.mark.parametrize("name", builtin_scene_names())
def test_every_builtin_loads_under_its_own_name(name):
    scene = load_scene(name)
    assert scene.name == name
    assert scene.source == f"built-in:{name}"
    for o in scene.obstacles:  # every crossing lies on the route, before the goal
        assert 0.0 < o.at < scene.robot.length
    text = (BUILTIN_SCENES_DIR / f"{name}.toml").read_text(encoding="utf-8")
    assert text.startswith(f"# {name}: "), "a built-in opens with a comment on what it shows"


def test_crossing_is_the_paper_scene_in_every_field():
    scene = load_scene("crossing")
    assert replace(scene, name=CROSSING_SCENE.name, source=CROSSING_SCENE.source) == CROSSING_SCENE
    assert scene_description(scene)["robot"] == scene_description(CROSSING_SCENE)["robot"]


def test_builtins_show_what_their_names_say():
    two = load_scene("two-lanes").obstacles
    assert len(two) == 2 and two[0].at != two[1].at
    assert {two[0].direction[1], two[1].direction[1]} == {1.0, -1.0}  # opposite sides
    (diagonal,) = load_scene("diagonal").obstacles
    assert diagonal.heading == 45.0 and not diagonal.exact(1)
    crosswalk = load_scene("crosswalk").obstacles
    assert len(crosswalk) == 5
    assert all(o.w <= 0.10 and not o.exact(1) for o in crosswalk)
    assert max(o.speed[1] - o.speed[0] for o in crosswalk) > 0.5  # spread speeds
    assert len(load_scene("intersection").obstacles) == 4


def test_a_builtin_name_with_spaces_around_it():
    assert load_scene(" crossing ") == load_scene("crossing")


# ---- files ------------------------------------------------------------------------------


def test_absent_keys_take_section_4s_defaults(tmp_path):
    scene = load_text(tmp_path, scene_text(), "mine.toml")
    assert scene.source == str(tmp_path / "mine.toml")
    assert replace(scene, name="crossing", source=CROSSING_SCENE.source) == CROSSING_SCENE


def test_numbers_are_held_as_floats_and_pairs_as_tuples(tmp_path):
    text = scene_text("speed = 1\nmax_steps = 90\n", [obstacle("at = 2\nrho = [1, 0]\n")])
    scene = load_text(tmp_path, text)
    assert type(scene.robot.speed) is float and type(scene.robot.max_steps) is int
    assert scene.obstacles[0].at == 2.0 and type(scene.obstacles[0].at) is float
    assert scene.obstacles[0].rho == (1.0, 0.0)


def test_a_path_object_and_a_byte_order_mark(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + scene_text().encode())
    assert load_scene(path).name == "t"


def test_several_obstacles_keep_their_order(tmp_path):
    obstacles = [obstacle(f"at = {a}\nheading = {h}\n") for a, h in ((2.0, 90), (4.0, -90))]
    scene = load_text(tmp_path, scene_text(obstacles=obstacles))
    assert [(o.at, o.heading) for o in scene.obstacles] == [(2.0, 90.0), (4.0, -90.0)]


# ---- descriptions -----------------------------------------------------------------------


@pytest.mark.parametrize("name", builtin_scene_names())
def test_description_round_trips_through_json(name):
    scene = load_scene(name)
    description = json.loads(json.dumps(scene_description(scene), allow_nan=False))
    assert scene_from_description(description) == scene
    assert set(description["robot"]) == {f for f in Robot.__dataclass_fields__}
    assert all(set(o) == set(Obstacle.__dataclass_fields__) for o in description["obstacles"])


@pytest.mark.parametrize("name", builtin_scene_names())
def test_scene_toml_loads_back_to_the_same_scene(name, tmp_path):
    scene = load_scene(name)
    again = load_text(tmp_path, scene_toml(scene), "again.toml")
    assert replace(again, source=scene.source) == scene


def test_description_of_an_obstacles_own_rho(tmp_path):
    scene = load_text(tmp_path, scene_text(obstacles=[obstacle("rho = [0.9, 0.0]\n")]))
    assert scene_description(scene)["obstacles"][0]["rho"] == [0.9, 0.0]
    assert scene_description(CROSSING_SCENE)["obstacles"][0]["rho"] is None


# ---- bad files --------------------------------------------------------------------------

HUGE = "0x" + "f" * 600  # an integer of 2,400 bits
BAD_FILES = {
    "unknown top-level key": (scene_text(top="robots = 1\n"), "robots", "did you mean 'robot'"),
    "[[obstacles]]": ('name = "t"\n[[obstacles]]\n', "obstacles", "did you mean 'obstacle'"),
    "unknown robot key": (scene_text("sped = 1.0\n"), "robot.sped", "did you mean 'speed'"),
    "unknown obstacle key": (
        scene_text(obstacles=[OBSTACLE, obstacle("headng = 90.0\n")]),
        "obstacle[2].headng",
        "did you mean 'heading'",
    ),
    "missing name": (scene_text(name=""), "name", "missing"),
    "name not a string": (scene_text(name="name = 3\n"), "name", "expected a string"),
    "name with a space": (scene_text(name='name = "my scene"\n'), "name", "not a scene name"),
    "string for a number": (scene_text('speed = "fast"\n'), "robot.speed", "expected a number"),
    "bool for a number": (scene_text("speed = true\n"), "robot.speed", "got true"),
    "bool in a pair": (
        scene_text(obstacles=[obstacle("speed = [0.5, false]\n")]),
        "obstacle[1].speed[1]",
        "expected a number",
    ),
    "float for an integer": (scene_text("max_steps = 150.0\n"), "robot.max_steps", "integer"),
    "zero steps": (scene_text("max_steps = 0\n"), "robot.max_steps", "valid range"),
    "huge integer": (scene_text(f"max_steps = {HUGE}\n"), "robot.max_steps", "2400 bits"),
    "huge integer for a number": (scene_text(f"speed = {HUGE}\n"), "robot.speed", "bits"),
    "date for a number": (scene_text("dt = 1979-05-27\n"), "robot.dt", "expected a number"),
    "short pair": (scene_text("start = [1.0]\n"), "robot.start", "a list of 1"),
    "long pair": (scene_text("goal = [1.0, 0.0, 0.0]\n"), "robot.goal", "a list of 3"),
    "number for a pair": (
        scene_text(obstacles=[obstacle("speed = 1.0\n")]),
        "obstacle[1].speed",
        "pair",
    ),
    "string in a pair": (scene_text('start = [1.0, "a"]\n'), "robot.start[1]", "'a'"),
    "nan": (scene_text("speed = nan\n"), "robot.speed", "not a finite number"),
    "inf": (scene_text("radius = inf\n"), "robot.radius", "not a finite number"),
    "overflowing float": (scene_text("commit = 1e400\n"), "robot.commit", "finite"),
    "nan in a pair": (
        scene_text(obstacles=[obstacle("rho = [nan, 0.0]\n")]),
        "obstacle[1].rho[0]",
        "finite",
    ),
    "negative speed": (scene_text("speed = -1.0\n"), "robot.speed", "valid range"),
    "zero dt": (scene_text("dt = 0\n"), "robot.dt", "valid range"),
    "table for a value": (scene_text(top="[robot.speed]\n"), "robot.speed", "got a table"),
    "robot not a table": (scene_text(top="robot = 3\n"), "robot", "expected a table"),
    "[[robot]]": ('name = "t"\n[[robot]]\n' + OBSTACLE, "robot", "got a list"),
    "goal at the start": (scene_text("goal = [-3.0, 0.0]\n"), "robot.goal", "beyond"),
    "far coordinate": (scene_text("goal = [1e12, 0.0]\n"), "robot.goal[0]", "valid range"),
    "lane along the route": (
        scene_text(obstacles=[OBSTACLE, obstacle("heading = 3.0\n")]),
        "obstacle[2].heading",
        "3.0 deg lies within 5 deg of the route's direction",
    ),
    "lane against the route": (
        scene_text(obstacles=[obstacle("heading = 178.0\n")]),
        "obstacle[1].heading",
        "within 5 deg",
    ),
    "heading beyond a turn": (
        scene_text(obstacles=[obstacle("heading = 400.0\n")]),
        "obstacle[1].heading",
        "valid range",
    ),
    "crossing at the start": (
        scene_text(obstacles=[obstacle("at = 0.0\n")]),
        "obstacle[1].at",
        "0.0 m is not strictly inside the route (0, 6) m",
    ),
    "crossing before the start": (
        scene_text(obstacles=[obstacle("at = -1.0\n")]),
        "obstacle[1].at",
        "not strictly inside the route",
    ),
    "crossing at the goal": (
        scene_text(obstacles=[obstacle("at = 6.0\n")]),
        "obstacle[1].at",
        "not strictly inside the route (0, 6) m",
    ),
    "crossing beyond the goal": (
        scene_text("goal = [1.0, 0.0]\n", [obstacle("at = 4.5\n")]),
        "obstacle[1].at",
        "(0, 4) m",
    ),
    "conflict square too small": (
        scene_text(obstacles=[OBSTACLE, obstacle("w = 0.4\n")]),
        "obstacle[2]",
        "conflict square",
    ),
    "conflict square too small at 45 deg": (
        scene_text("radius = 0.4\n", [obstacle("heading = 45.0\n")]),
        "obstacle[1]",
        "0.4243",
    ),
    "no obstacle": (scene_text(obstacles=()), "obstacle", "at least one obstacle"),
    "empty obstacle list": (
        scene_text(obstacles=(), top="obstacle = []\n"),
        "obstacle",
        "at least one",
    ),
    "[obstacle] once": ('name = "t"\n[obstacle]\nat = 2.0\n', "obstacle", "two brackets"),
    "obstacle not a table": (
        scene_text(obstacles=(), top="obstacle = [1, 2]\n"),
        "obstacle[1]",
        "table",
    ),
    "too many obstacles": (
        scene_text(obstacles=[OBSTACLE] * (MAX_OBSTACLES + 1)),
        "obstacle",
        f"more than a scene's {MAX_OBSTACLES}",
    ),
    "reversed range": (
        scene_text(obstacles=[obstacle("start = [-0.5, -4.0]\n")]),
        "obstacle[1].start",
        "min <= max",
    ),
    "negative obstacle speed": (
        scene_text(obstacles=[obstacle("speed = [-1.0, 1.0]\n")]),
        "obstacle[1].speed[0]",
        "valid range",
    ),
    "one across deviation": (
        scene_text(obstacles=[obstacle("sigma_p = [0.3, 0.1]\nsigma_v = [0.2, 0.0]\n")]),
        "obstacle[1].sigma_v[1]",
        "exact",
    ),
    "exact along axis": (
        scene_text(obstacles=[obstacle("sigma_p = [0.0, 0.0]\nsigma_v = [0.0, 0.0]\n")]),
        "obstacle[1].sigma_p[0]",
        "along-lane axis needs errors",
    ),
    "negative deviation": (
        scene_text(obstacles=[obstacle("sigma_p = [-0.3, 0.0]\n")]),
        "obstacle[1].sigma_p[0]",
        "valid range",
    ),
    "tiny deviation": (
        scene_text(obstacles=[obstacle("sigma_v = [1e-20, 0.0]\n")]),
        "obstacle[1].sigma_v[0]",
        "valid range",
    ),
    "correlation beyond 1": (
        scene_text(obstacles=[obstacle("rho = [1.5, 0.0]\n")]),
        "obstacle[1].rho[0]",
        "valid range",
    ),
    "one correlation for a pair": (
        scene_text(obstacles=[obstacle("rho = 0.9\n")]),
        "obstacle[1].rho",
        "pair",
    ),
    "malformed TOML": ('name = "t"\n[robot\n', "bad.toml", "malformed TOML"),
    "key set twice": (scene_text("dt = 0.2\ndt = 0.1\n"), "bad.toml", "malformed TOML"),
    "deeply nested": ('name = "t"\nx = ' + "[" * 5000 + "]" * 5000 + "\n", "bad.toml", "TOML"),
    "a dotted key of many parts": ("a" + ".a" * 5000 + " = 1\n", "bad.toml", "'.' characters"),
    "not UTF-8": (b'name = "\xff"\n', "bad.toml", "not UTF-8"),
    "an integer of 5,000 digits": (
        scene_text("max_steps = " + "9" * 5000 + "\n"),
        "bad.toml",
        "digits",
    ),
    "a key with a line break": (scene_text(top='"a\\nb" = 1\n'), "a\\nb", "unknown key"),
}


@pytest.mark.parametrize("case", BAD_FILES, ids=list(BAD_FILES))
def test_bad_scene_file_is_one_line_naming_the_file_and_the_key(case, tmp_path):
    text, key, says = BAD_FILES[case]
    message = refused(lambda: load_text(tmp_path, text))
    assert message.startswith(f"scene {tmp_path / 'bad.toml'}: "), message
    assert key in message and says in message, message
    assert len(message) < 400, message


def test_an_unknown_name_lists_the_builtins_and_the_closest(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    message = refused(lambda: load_scene("crosing"))
    assert "'crosing'" in message and "did you mean 'crossing'" in message
    assert ", ".join(builtin_scene_names()) in message
    assert "neither a built-in" in refused(lambda: load_scene("nope.toml"))


def test_a_folder_is_not_a_scene_file(tmp_path):
    assert "it is a folder" in refused(lambda: load_scene(str(tmp_path)))


def test_a_link_to_nothing(tmp_path):
    link = tmp_path / "gone.toml"
    link.symlink_to(tmp_path / "missing.toml")
    message = refused(lambda: load_scene(str(link)))
    assert "gone.toml" in message and "does not exist" in message


def test_a_file_too_large(tmp_path, monkeypatch):
    monkeypatch.setattr(scenefile, "SCENE_FILE_MAX_BYTES", 100)
    message = refused(lambda: load_text(tmp_path, scene_text() + "# " + "x" * 200 + "\n"))
    assert "bad.toml" in message and "more than a scene file's 100" in message


def test_an_unreadable_file(tmp_path, monkeypatch):
    path = tmp_path / "locked.toml"
    path.write_text(scene_text())

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "open", denied)  # as a file without read permission
    message = refused(lambda: load_scene(str(path)))
    assert "locked.toml" in message and "cannot read it (Permission denied)" in message


# ---- the model's own checks -------------------------------------------------------------


def test_model_messages_start_with_the_key_path():
    with pytest.raises(ValueError, match=r"^obstacle\.heading: "):
        Obstacle(heading=-2.0)
    with pytest.raises(ValueError, match=r"^robot\.speed: "):
        Robot(speed=True)
    with pytest.raises(ValueError, match=r"^obstacle\[1\]\.at: "):
        Scene(obstacles=(Obstacle(at=9.0),))
    with pytest.raises(ValueError, match=r"^obstacle: 0 obstacles"):
        Scene(obstacles=())
