"""Scene files of section 11: pipelines, regimes and [common] in a file, the example
pipeline scenes of runs/pipelines, and bad files refused in one line naming the key."""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path

import pytest

from sim.errors import UsageError
from sim.model.scene import Common, Obstacle, Regime, Scene
from sim.model.scenefile import (
    BUILTIN_PIPELINES_DIR,
    BUILTIN_SCENES_DIR,
    builtin_pipeline_names,
    builtin_scene_names,
    load_scene,
    scene_description,
    scene_from_description,
    scene_toml,
)

EXAMPLES = (
    "kalman-crossing",
    "difference-crossing",
    "common-two-lanes",
    "regimes-crossing",
    "mismatched-crossing",
)
NEW_FIELDS = ("pipeline", "sigma_z", "window", "q", "q_true", "regime", "regimes")
KALMAN = '[[obstacle]]\npipeline = "kalman"\nsigma_z = [0.3, 0.0]\nq = [0.5, 0.0]\n'
DIFFERENCE = '[[obstacle]]\npipeline = "difference"\nsigma_z = [0.25, 0.0]\n'
INJECTED = "[[obstacle]]\n"


def scene_text(*obstacles: str, top: str = "", robot: str = "") -> str:
    head = 'name = "t"\n' + top + ("[robot]\n" + robot if robot else "")
    return head + "".join(obstacles or (INJECTED,))


def regime(body: str) -> str:
    return "[[obstacle.regime]]\n" + body


def load_text(tmp_path: Path, text: str, name: str = "bad.toml") -> Scene:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return load_scene(str(path))


def refused(call) -> str:
    """The one-line message of the UsageError that `call()` raises."""
    with pytest.raises(UsageError) as info:
        call()
    message = str(info.value)
    assert "\n" not in message and "\r" not in message, message
    return message


# ---- the examples -------------------------------------------------------------------------


def test_the_examples_are_there_and_not_among_the_builtin_scenes():
    assert set(builtin_pipeline_names()) >= set(EXAMPLES)
    assert list(builtin_pipeline_names()) == sorted(builtin_pipeline_names())
    assert {p.stem for p in BUILTIN_PIPELINES_DIR.glob("*.toml")} == set(builtin_pipeline_names())
    assert {p.stem for p in BUILTIN_SCENES_DIR.glob("*.toml")} == set(builtin_scene_names())
    assert not set(builtin_scene_names()) & set(builtin_pipeline_names())


@pytest.mark.parametrize("name", EXAMPLES)
def test_every_example_loads_by_name_and_opens_with_a_comment(name):
    scene = load_scene(name)
    assert scene.name == name and scene.source == f"built-in:{name}"
    assert scene.has_pipelines
    assert load_scene(f" {name} ") == scene
    text = (BUILTIN_PIPELINES_DIR / f"{name}.toml").read_text(encoding="utf-8")
    assert text.startswith(f"# {name}: "), "an example opens with a comment on what it shows"


def test_the_examples_show_what_their_names_say():
    crossing = load_scene("crossing")
    (kalman,) = load_scene("kalman-crossing").obstacles
    assert kalman.pipeline == "kalman" and kalman.sigma_z == (0.3, 0.0) and kalman.q == (0.5, 0.0)
    assert kalman.q_true is None and kalman.moving_axes() == (True, False)
    same = ("at", "heading", "start", "speed", "w")
    assert all(getattr(kalman, k) == getattr(crossing.obstacles[0], k) for k in same)
    assert load_scene("kalman-crossing").robot == crossing.robot

    (difference,) = load_scene("difference-crossing").obstacles
    assert difference.pipeline == "difference" and difference.window == 5
    assert difference.sigma_z == (0.25, 0.0) and difference.exact(1)

    two = load_scene("common-two-lanes")
    assert two.common == Common(phi=0.9, sigma=0.2)
    assert [o.pipeline for o in two.obstacles] == ["difference", "difference"]
    assert [o.direction[1] for o in two.obstacles] == [1.0, -1.0]  # opposite signs
    lanes = load_scene("two-lanes")
    assert two.robot == lanes.robot
    assert [o.at for o in two.obstacles] == [o.at for o in lanes.obstacles]

    (rain,) = load_scene("regimes-crossing").obstacles
    assert rain.pipeline == "kalman" and rain.regime == "clear"
    assert rain.regimes == (Regime(from_step=12, name="rain", sigma_z=(0.6, 0.0)),)
    assert rain.values_at(11).name == "clear" and rain.values_at(11).sigma_z == (0.3, 0.0)
    assert rain.values_at(12).name == "rain" and rain.values_at(12).sigma_z == (0.6, 0.0)
    assert rain.values_at(12).q == (0.5, 0.0)

    (mismatched,) = load_scene("mismatched-crossing").obstacles
    assert mismatched.q_true == (2 * mismatched.q[0], 0.0)


def test_the_kalman_example_has_a_clearly_positive_steady_state_rho():
    """The steady-state posterior of the example's filter (the Riccati fixed point)."""
    np = pytest.importorskip("numpy")
    scene = load_scene("kalman-crossing")
    (o,), dt = scene.obstacles, scene.robot.dt
    F, H = np.array([[1.0, dt], [0.0, 1.0]]), np.array([[1.0, 0.0]])
    Q = o.q[0] ** 2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    P = np.eye(2)
    for _ in range(2000):
        prior = F @ P @ F.T + Q
        gain = prior @ H.T / (H @ prior @ H.T + o.sigma_z[0] ** 2)
        P = (np.eye(2) - gain @ H) @ prior
    rho = P[0, 1] / np.sqrt(P[0, 0] * P[1, 1])
    assert 0.6 < rho < 0.75


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_description_round_trips_through_json(name):
    scene = load_scene(name)
    description = json.loads(json.dumps(scene_description(scene), allow_nan=False))
    assert scene_from_description(description) == scene
    assert all(set(o) == set(Obstacle.__dataclass_fields__) for o in description["obstacles"])
    common = description["common"]
    assert common is None or set(common) == set(Common.__dataclass_fields__)
    for o in description["obstacles"]:
        assert all(set(r) == set(Regime.__dataclass_fields__) for r in o["regimes"])


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_scene_toml_loads_back_to_the_same_scene(name, tmp_path):
    scene = load_scene(name)
    again = load_text(tmp_path, scene_toml(scene), "again.toml")
    assert replace(again, source=scene.source) == scene


def test_a_scene_of_every_kind_round_trips(tmp_path):
    """Injected regimes with their own rho, a named difference regime, a mismatched
    filter's regimes, and [common] without a Kalman filter."""
    injected = Obstacle(
        at=1.5,
        rho=(0.5, 0.0),
        regime="day",
        regimes=(
            Regime(from_step=3, name="dusk", sigma_p=(0.4, 0.0), rho=(0.9, 0.0)),
            Regime(from_step=9, name="night", sigma_v=(0.5, 0.0)),
        ),
    )
    difference = Obstacle(
        at=3.0,
        heading=45.0,
        pipeline="difference",
        sigma_z=(0.2, 0.1),
        window=3,
        w=0.1,
        regimes=(Regime(from_step=4, name="fog", sigma_z=(0.4, 0.2)),),
    )
    scene = Scene(
        name="every-kind",
        obstacles=(injected, difference),
        common=Common(phi=0.5, sigma=0.05),
        source="here",
    )
    description = json.loads(json.dumps(scene_description(scene)))
    assert scene_from_description(description) == scene
    again = load_text(tmp_path, scene_toml(scene), "again.toml")
    assert replace(again, source="here") == scene

    kalman = Obstacle(
        pipeline="kalman",
        sigma_z=(0.3, 0.2),
        q=(0.5, 0.4),
        q_true=(1.0, 0.0),
        regimes=(Regime(from_step=5, name="late", q=(0.7, 0.6), q_true=(0.1, 0.2)),),
    )
    scene = Scene(name="kalman", obstacles=(kalman,))
    assert scene_from_description(json.loads(json.dumps(scene_description(scene)))) == scene
    again = load_text(tmp_path, scene_toml(scene), "kalman.toml")
    assert replace(again, source=scene.source) == scene


def test_scene_toml_writes_only_the_keys_of_each_pipeline():
    text = scene_toml(load_scene("kalman-crossing"))
    assert "sigma_p" not in text and "window" not in text and "rho" not in text
    plain = scene_toml(load_scene("crossing"))
    for key in ("pipeline", "sigma_z", "window", "q", "regime", "common"):
        assert key not in plain, key  # a section-10 scene's file is as before


def test_scene_toml_refuses_a_value_its_pipeline_has_not():
    scene = Scene(obstacles=(Obstacle(pipeline="kalman", sigma_z=(0.3, 0.0), q=(0.5, 0.0),
                                      sigma_p=(0.4, 0.0)),))  # fmt: skip
    with pytest.raises(ValueError, match=r"obstacle\[1\]\.sigma_p: .*'kalman'"):
        scene_toml(scene)


def test_an_older_description_without_section_11_keys():
    description = scene_description(load_scene("two-lanes"))
    del description["common"]
    for o in description["obstacles"]:
        for key in NEW_FIELDS:
            del o[key]
    assert scene_from_description(description) == load_scene("two-lanes")


# ---- the built-in scenes are as before ------------------------------------------------------


@pytest.mark.parametrize("name", builtin_scene_names())
def test_every_builtin_scene_has_the_new_fields_at_their_defaults(name):
    import tomllib

    scene = load_scene(name)
    assert scene.common is None and not scene.has_pipelines
    defaults = {f.name: f.default for f in fields(Obstacle)}
    doc = tomllib.loads((BUILTIN_SCENES_DIR / f"{name}.toml").read_text(encoding="utf-8"))
    assert len(doc["obstacle"]) == scene.n_obstacles
    for o, table in zip(scene.obstacles, doc["obstacle"], strict=True):
        for key in NEW_FIELDS:
            assert getattr(o, key) == defaults[key], (name, key)
        for key in ("at", "heading", "start", "speed", "w", "sigma_p", "sigma_v", "rho"):
            value = table.get(key, defaults[key])
            expected = tuple(value) if isinstance(value, list) else value
            assert getattr(o, key) == expected, (name, key)
    assert (
        Scene(
            name=scene.name,
            robot=scene.robot,
            obstacles=tuple(replace(o) for o in scene.obstacles),
            source=scene.source,
        )
        == scene
    )


def test_an_unknown_name_lists_the_scenes_and_the_pipelines(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    message = refused(lambda: load_scene("kalman-crosing"))
    assert "did you mean 'kalman-crossing'" in message
    assert ", ".join(builtin_scene_names()) in message
    assert "pipelines: " + ", ".join(builtin_pipeline_names()) in message


# ---- bad files ----------------------------------------------------------------------------

STEP0 = regime('from_step = 0\nname = "clear"\n')
RAIN = regime('from_step = 12\nname = "rain"\nsigma_z = [0.6, 0.0]\n')
BAD_FILES = {
    # pipelines
    "unknown pipeline": (
        scene_text('[[obstacle]]\npipeline = "kalmn"\n'),
        "obstacle[1].pipeline",
        "'kalmn' is not a pipeline (did you mean 'kalman'?); valid: injected, difference",
    ),
    "pipeline not a string": (
        scene_text("[[obstacle]]\npipeline = 2\n"),
        "obstacle[1].pipeline",
        "expected a string, got 2",
    ),
    "sigma_p on difference": (
        scene_text(INJECTED, DIFFERENCE + "sigma_p = [0.3, 0.0]\n"),
        "obstacle[2].sigma_p",
        "does not apply to the pipeline 'difference'",
    ),
    "sigma_v on kalman": (
        scene_text(KALMAN + "sigma_v = [0.2, 0.0]\n"),
        "obstacle[1].sigma_v",
        "does not apply to the pipeline 'kalman'",
    ),
    "rho on kalman": (
        scene_text(KALMAN + "rho = [0.9, 0.0]\n"),
        "obstacle[1].rho",
        "does not apply to the pipeline 'kalman'",
    ),
    "rho on difference": (
        scene_text(DIFFERENCE + "rho = [0.9, 0.0]\n"),
        "obstacle[1].rho",
        "what its estimator makes",
    ),
    "sigma_z on injected": (
        scene_text("[[obstacle]]\nsigma_z = [0.3, 0.0]\n"),
        "obstacle[1].sigma_z",
        "does not apply to the pipeline 'injected'",
    ),
    "sigma_z on explicitly injected": (
        scene_text('[[obstacle]]\npipeline = "injected"\nsigma_z = [0.3, 0.0]\n'),
        "obstacle[1].sigma_z",
        "does not apply to the pipeline 'injected'",
    ),
    "window on injected": (
        scene_text("[[obstacle]]\nwindow = 5\n"),
        "obstacle[1].window",
        "the pipeline 'difference''s",
    ),
    "q on injected": (
        scene_text("[[obstacle]]\nq = [0.5, 0.0]\n"),
        "obstacle[1].q",
        "the pipeline 'kalman''s",
    ),
    "q_true on injected": (
        scene_text("[[obstacle]]\nq_true = [0.5, 0.0]\n"),
        "obstacle[1].q_true",
        "does not apply to the pipeline 'injected'",
    ),
    "window on kalman": (
        scene_text(KALMAN + "window = 5\n"),
        "obstacle[1].window",
        "does not apply to the pipeline 'kalman'",
    ),
    "q on difference": (
        scene_text(DIFFERENCE + "q = [0.5, 0.0]\n"),
        "obstacle[1].q",
        "does not apply to the pipeline 'difference'",
    ),
    "q_true on difference": (
        scene_text(DIFFERENCE + "q_true = [0.5, 0.0]\n"),
        "obstacle[1].q_true",
        "does not apply to the pipeline 'difference'",
    ),
    "kalman without sigma_z": (
        scene_text('[[obstacle]]\npipeline = "kalman"\nq = [0.5, 0.0]\n'),
        "obstacle[1].sigma_z",
        "missing: an obstacle of the pipeline 'kalman' sets it",
    ),
    "kalman without q": (
        scene_text('[[obstacle]]\npipeline = "kalman"\nsigma_z = [0.3, 0.0]\n'),
        "obstacle[1].q",
        "missing",
    ),
    "difference without sigma_z": (
        scene_text('[[obstacle]]\npipeline = "difference"\n'),
        "obstacle[1].sigma_z",
        "missing",
    ),
    "exact along axis": (
        scene_text('[[obstacle]]\npipeline = "difference"\nsigma_z = [0.0, 0.0]\n'),
        "obstacle[1].sigma_z[0]",
        "the along-lane axis needs errors",
    ),
    "negative sigma_z": (
        scene_text('[[obstacle]]\npipeline = "difference"\nsigma_z = [-0.3, 0.0]\n'),
        "obstacle[1].sigma_z[0]",
        "valid range",
    ),
    "q zero on a filtered axis": (
        scene_text('[[obstacle]]\npipeline = "kalman"\nsigma_z = [0.3, 0.0]\nq = [0.0, 0.0]\n'),
        "obstacle[1].q[0]",
        "needs an acceleration noise",
    ),
    "q zero on a noisy across axis": (
        scene_text('[[obstacle]]\npipeline = "kalman"\nsigma_z = [0.3, 0.1]\nq = [0.5, 0.0]\n'),
        "obstacle[1].q[1]",
        "the Kalman filter of the across axis",
    ),
    "negative q": (
        scene_text('[[obstacle]]\npipeline = "kalman"\nsigma_z = [0.3, 0.0]\nq = [-0.5, 0]\n'),
        "obstacle[1].q[0]",
        "valid range",
    ),
    "q on an exact axis": (
        scene_text('[[obstacle]]\npipeline = "kalman"\nsigma_z = [0.3, 0.0]\nq = [0.5, 0.5]\n'),
        "obstacle[1].q[1]",
        "which is exact",
    ),
    "q_true on an exact axis": (
        scene_text(KALMAN + "q_true = [1.0, 0.2]\n"),
        "obstacle[1].q_true[1]",
        "which is exact",
    ),
    "q_true not a pair": (
        scene_text(KALMAN + "q_true = 1.0\n"),
        "obstacle[1].q_true",
        "expected a pair",
    ),
    "window 0": (scene_text(DIFFERENCE + "window = 0\n"), "obstacle[1].window", "valid range"),
    "window not an integer": (
        scene_text(DIFFERENCE + "window = 2.5\n"),
        "obstacle[1].window",
        "expected an integer, got 2.5",
    ),
    "window a bool": (
        scene_text(DIFFERENCE + "window = true\n"),
        "obstacle[1].window",
        "expected an integer, got true",
    ),
    "window a string": (
        scene_text(DIFFERENCE + 'window = "5"\n'),
        "obstacle[1].window",
        "expected an integer",
    ),
    "unknown obstacle key": (
        scene_text(KALMAN + "q_tru = [1.0, 0.0]\n"),
        "obstacle[1].q_tru",
        "did you mean 'q_true'",
    ),
    # common
    "phi 1": (scene_text(top="[common]\nphi = 1.0\n"), "common.phi", "valid range [0, 1)"),
    "negative phi": (scene_text(top="[common]\nphi = -0.1\n"), "common.phi", "valid range"),
    "sigma 0": (scene_text(top="[common]\nsigma = 0.0\n"), "common.sigma", "valid range"),
    "negative sigma": (scene_text(top="[common]\nsigma = -0.2\n"), "common.sigma", "valid range"),
    "sigma a string": (
        scene_text(top='[common]\nsigma = "0.2"\n'),
        "common.sigma",
        "expected a number",
    ),
    "unknown common key": (
        scene_text(top="[common]\nphi = 0.5\nsigm = 0.2\n"),
        "common.sigm",
        "did you mean 'sigma'",
    ),
    "common not a table": (scene_text(top="common = 0.2\n"), "common", "expected a table"),
    "[[common]]": (scene_text(top="[[common]]\nphi = 0.5\n"), "common", "got a list of 1"),
    "unknown top-level key": (scene_text(top="comon = 1\n"), "comon", "did you mean 'common'"),
    "common with kalman": (
        scene_text(INJECTED, KALMAN, top="[common]\nphi = 0.5\nsigma = 0.1\n"),
        "obstacle[2].pipeline",
        "'kalman' with [common]",
    ),
    # regimes
    "regime at max_steps": (
        scene_text(KALMAN + regime('from_step = 150\nname = "rain"\nsigma_z = [0.6, 0.0]\n')),
        "obstacle[1].regime[1].from_step",
        "150 is not before robot.max_steps 150",
    ),
    "regime beyond max_steps": (
        scene_text(
            KALMAN + regime('from_step = 30\nname = "rain"\nsigma_z = [0.6, 0.0]\n'),
            robot="max_steps = 20\n",
        ),
        "obstacle[1].regime[1].from_step",
        "30 is not before robot.max_steps 20",
    ),
    "regime beyond max_steps after step 0": (
        scene_text(INJECTED, KALMAN + STEP0 + RAIN, robot="max_steps = 12\n"),
        "obstacle[2].regime[2].from_step",
        "not before robot.max_steps 12",
    ),
    "regimes out of order": (
        scene_text(KALMAN + RAIN + regime('from_step = 5\nname = "fog"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[2].from_step",
        "5 is not after the step before it (12)",
    ),
    "regimes at one step": (
        scene_text(KALMAN + RAIN + regime('from_step = 12\nname = "fog"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[2].from_step",
        "increasing step order",
    ),
    "regimes out of order after step 0": (
        scene_text(KALMAN + STEP0 + RAIN + regime('from_step = 5\nname = "fog"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[3].from_step",
        "5 is not after the step before it (12)",
    ),
    "duplicate regime names": (
        scene_text(KALMAN + RAIN + regime('from_step = 20\nname = "rain"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[2].name",
        "'rain' names an earlier regime too",
    ),
    "a regime named as the own values": (
        scene_text(KALMAN + STEP0 + regime('from_step = 20\nname = "clear"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[2].name",
        "'clear' is also the name of the obstacle's own values",
    ),
    "a regime named base": (
        scene_text(KALMAN + regime('from_step = 20\nname = "base"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[1].name",
        "'base' unless set",
    ),
    "step 0 not first": (
        scene_text(KALMAN + RAIN + STEP0),
        "obstacle[1].regime[2].from_step",
        "0 is not after the step before it (12)",
    ),
    "step 0 with values": (
        scene_text(KALMAN + regime('from_step = 0\nname = "clear"\nsigma_z = [0.3, 0.0]\n')),
        "obstacle[1].regime[1].sigma_z",
        "only names the obstacle's own values",
    ),
    "step 0 with a bad name": (
        scene_text(KALMAN + regime('from_step = 0\nname = "a b"\n')),
        "obstacle[1].regime[1].name",
        "'a b' is not a regime name",
    ),
    "negative step": (
        scene_text(KALMAN + regime('from_step = -1\nname = "x"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[1].from_step",
        "-1 is not a step",
    ),
    "float step": (
        scene_text(KALMAN + regime('from_step = 12.0\nname = "x"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[1].from_step",
        "expected an integer, got 12.0",
    ),
    "regime without from_step": (
        scene_text(KALMAN + regime('name = "rain"\nsigma_z = [0.6, 0.0]\n')),
        "obstacle[1].regime[1].from_step",
        "missing",
    ),
    "regime without a name": (
        scene_text(KALMAN + regime("from_step = 12\nsigma_z = [0.6, 0.0]\n")),
        "obstacle[1].regime[1].name",
        "missing",
    ),
    "regime name not a string": (
        scene_text(KALMAN + regime("from_step = 12\nname = 3\nsigma_z = [0.6, 0.0]\n")),
        "obstacle[1].regime[1].name",
        "expected a string, got 3",
    ),
    "regime name with a space": (
        scene_text(KALMAN + regime('from_step = 12\nname = "heavy rain"\nq = [1.0, 0.0]\n')),
        "obstacle[1].regime[1].name",
        "is not a regime name",
    ),
    "regime changes nothing": (
        scene_text(DIFFERENCE + regime('from_step = 12\nname = "same"\n')),
        "obstacle[1].regime[1]",
        "changes nothing: set one of sigma_z",
    ),
    "unknown regime key": (
        scene_text(KALMAN + regime('from_step = 12\nname = "x"\nsigma_zz = [0.6, 0.0]\n')),
        "obstacle[1].regime[1].sigma_zz",
        "did you mean 'sigma_z'",
    ),
    "sigma_p in a kalman regime": (
        scene_text(KALMAN + regime('from_step = 12\nname = "x"\nsigma_p = [0.6, 0.0]\n')),
        "obstacle[1].regime[1].sigma_p",
        "does not apply to the pipeline 'kalman'",
    ),
    "rho in a difference regime": (
        scene_text(DIFFERENCE + regime('from_step = 12\nname = "x"\nrho = [0.6, 0.0]\n')),
        "obstacle[1].regime[1].rho",
        "does not apply to the pipeline 'difference'",
    ),
    "q in a difference regime": (
        scene_text(DIFFERENCE + regime('from_step = 12\nname = "x"\nq = [0.6, 0.0]\n')),
        "obstacle[1].regime[1].q",
        "does not apply to the pipeline 'difference'",
    ),
    "sigma_z in an injected regime": (
        scene_text(INJECTED + regime('from_step = 12\nname = "x"\nsigma_z = [0.6, 0.0]\n')),
        "obstacle[1].regime[1].sigma_z",
        "does not apply to the pipeline 'injected'",
    ),
    "a regime's q zero": (
        scene_text(KALMAN + regime('from_step = 12\nname = "x"\nq = [0.0, 0.0]\n')),
        "obstacle[1].regime[1].q[0]",
        "needs an acceleration noise",
    ),
    "a regime's negative sigma_z": (
        scene_text(KALMAN + regime('from_step = 12\nname = "x"\nsigma_z = [-0.6, 0.0]\n')),
        "obstacle[1].regime[1].sigma_z[0]",
        "valid range",
    ),
    "a regime's sigma_z not a pair": (
        scene_text(KALMAN + regime('from_step = 12\nname = "x"\nsigma_z = 0.6\n')),
        "obstacle[1].regime[1].sigma_z",
        "expected a pair",
    ),
    "a regime makes an exact axis noisy": (
        scene_text(KALMAN + regime('from_step = 12\nname = "x"\nsigma_z = [0.6, 0.1]\n')),
        "obstacle[1].regime[1].sigma_z[1]",
        "the across axis is exact in the obstacle's own values",
    ),
    "an injected regime makes an exact axis noisy": (
        scene_text(INJECTED + regime('from_step = 12\nname = "x"\nsigma_p = [0.3, 0.1]\n')),
        "obstacle[1].regime[1].sigma_p[1]",
        "the across axis is exact",
    ),
    "an injected regime's correlation beyond 1": (
        scene_text(INJECTED + regime('from_step = 12\nname = "x"\nrho = [1.5, 0.0]\n')),
        "obstacle[1].regime[1].rho[0]",
        "valid range",
    ),
    "a regime in the second obstacle": (
        scene_text(INJECTED, KALMAN + STEP0 + regime('from_step = 3\nname = "x"\nwindow = 2\n')),
        "obstacle[2].regime[2].window",
        "unknown key",
    ),
    "[obstacle.regime] once": (
        scene_text(KALMAN + '[obstacle.regime]\nfrom_step = 3\nname = "x"\n'),
        "obstacle[1].regime",
        "two brackets",
    ),
    "regime a number": (
        scene_text(KALMAN + "regime = 3\n"),
        "obstacle[1].regime",
        "expected a regime name or [[obstacle.regime]] tables, got 3",
    ),
    "regime a list of numbers": (
        scene_text(KALMAN + "regime = [1]\n"),
        "obstacle[1].regime[1]",
        "expected a table [[obstacle.regime]]",
    ),
    "own regime name with a space": (
        scene_text(KALMAN + 'regime = "a b"\n'),
        "obstacle[1].regime",
        "'a b' is not a regime name",
    ),
    "own regime name beside regime tables": (
        scene_text(KALMAN + 'regime = "clear"\n' + RAIN),
        "bad.toml",
        "name its own values in a first [[obstacle.regime]] with from_step = 0",
    ),
}


@pytest.mark.parametrize("case", BAD_FILES, ids=list(BAD_FILES))
def test_bad_pipeline_file_is_one_line_naming_the_file_and_the_key(case, tmp_path):
    text, key, says = BAD_FILES[case]
    message = refused(lambda: load_text(tmp_path, text))
    prefix = f"scene {tmp_path / 'bad.toml'}: "
    assert message.startswith(prefix), message
    if key != "bad.toml":
        assert message[len(prefix) :].startswith(f"{key}: "), message
    assert says in message, message
    assert len(message) < 400, message


def test_files_that_are_fine(tmp_path):
    """What the refusals above leave alone: a named obstacle without regimes, a step-0
    table alone, an empty [common] (its defaults) and [common] beside injected errors."""
    (o,) = load_text(tmp_path, scene_text(KALMAN + 'regime = "clear"\n')).obstacles
    assert o.regime == "clear" and o.regimes == ()
    (o,) = load_text(tmp_path, scene_text(KALMAN + STEP0)).obstacles
    assert o.regime == "clear" and o.regimes == ()
    assert load_text(tmp_path, scene_text(top="[common]\n")).common == Common()
    scene = load_text(tmp_path, scene_text(DIFFERENCE, top="[common]\nphi = 0\nsigma = 1\n"))
    assert scene.common == Common(phi=0.0, sigma=1.0) and type(scene.common.phi) is float
    (o,) = load_text(tmp_path, scene_text(KALMAN + "q_true = [0.0, 0.0]\n")).obstacles
    assert o.q_true == (0.0, 0.0)  # a truth of constant speed under a filter that expects more


def test_the_regime_hint_only_for_its_own_mistake(tmp_path):
    message = refused(lambda: load_text(tmp_path, scene_text(robot="dt = 0.2\ndt = 0.1\n")))
    assert "malformed TOML" in message and "from_step = 0" not in message
