"""A scene trial's replay is that trial of the scene's batch, step records and all."""

import json
import subprocess
import sys
from dataclasses import asdict

import numpy as np
import pytest

from estimators.interfaces import PAPER_INTERFACES
from sim.engines.scene_run import SceneModel, run_scene_batch
from sim.errors import UsageError
from sim.experiments import trial
from sim.experiments.scene_trial import SceneTrialConfig, replay_scene_trial
from sim.experiments.scene_trial import config_from as scene_config_from
from sim.experiments.trial import TrialConfig, replay_trial
from sim.model.deployment import Condition
from sim.model.scene_outcomes import SCENE_FIELDS
from sim.options import read_all


def _batch_outcome(config: SceneTrialConfig, name: str):
    (out,) = run_scene_batch(
        [(Condition(config.rho, name, config.alpha), config.combine)],
        1,
        config.scene_model(),
        SceneModel.of(config.engine_model()),
        first_trial=config.index,
    )
    return out


@pytest.mark.parametrize(
    ("scene", "index", "combine"),
    [("diagonal", 61, "product"), ("intersection", 35, "union"), ("two-lanes", 7, "max")],
)
def test_the_records_are_the_batch_trial(scene, index, combine):
    config = SceneTrialConfig(
        scene=scene, index=index, rho=0.9, interfaces=tuple(PAPER_INTERFACES), combine=combine
    )
    replay = replay_scene_trial(config)
    assert list(replay.runs) == list(PAPER_INTERFACES)
    for name, run in replay.runs.items():
        batch = _batch_outcome(config, name)
        for key in SCENE_FIELDS:
            assert np.array_equal(getattr(run.outcome, key), getattr(batch, key)), (name, key)
        # the step records tell the same story as the outcomes
        stops = sum(not s.go for s in run.steps)
        assert stops == int(batch.stop_steps[0])
        hits = [s.step for s in run.steps if s.collided]
        assert (hits[0] if hits else -1) == int(batch.first_collision_step[0])
        if hits:
            first = run.steps[hits[0]].hit[0]
            assert first == int(batch.first_obstacle[0])
            assert replay.outcomes()[name]["first_obstacle_hit"] == first + 1


def test_the_crossing_scene_replays_the_crossing():
    names = tuple(PAPER_INTERFACES)
    crossing = replay_trial(TrialConfig(index=40, rho=0.9, interfaces=names))
    scene = replay_scene_trial(
        SceneTrialConfig(scene="crossing", index=40, rho=0.9, interfaces=names)
    )
    for name in names:
        a, b = crossing.runs[name], scene.runs[name]
        for key in ("collided", "swept_collided", "first_collision_step", "stop_steps", "steps"):
            assert np.array_equal(getattr(a.outcome, key), getattr(b.outcome, key)), (name, key)
        assert [s.risk for s in a.steps] == [s.obstacles[0].risk for s in b.steps]
        assert [s.go for s in a.steps] == [s.go for s in b.steps]
        assert [s.robot_x for s in a.steps] == [s.robot[0] for s in b.steps]
        assert [s.obstacle_y for s in a.steps] == [s.obstacles[0].position[1] for s in b.steps]
        assert [s.pred_mean for s in a.steps] == [s.obstacles[0].predicted[1] for s in b.steps]


def test_the_world_law_is_the_lane_law_turned():
    config = SceneTrialConfig(
        scene="diagonal", index=3, rho=0.9, interfaces=("oracle", "conformal")
    )
    replay = replay_scene_trial(config)
    lane = np.array(replay.lanes[0])
    normal = np.array([-lane[1], lane[0]])
    point = np.array(replay.crossings[0])
    for name, run in replay.runs.items():
        for s in run.steps:
            o = s.obstacles[0]
            want = point + o.along[0] * lane + o.across[0] * normal
            np.testing.assert_allclose(o.predicted, want, atol=1e-12)
            xx, xy, yy = o.cov
            cov = np.array([[xx, xy], [xy, yy]])
            np.testing.assert_allclose(lane @ cov @ lane, o.along[1], rtol=1e-12)
            np.testing.assert_allclose(normal @ cov @ normal, o.across[1], rtol=1e-12)
            assert o.rank == 2
            assert o.region == ("rectangle" if name == "conformal" else "ellipse")


def test_an_exact_across_axis_is_rank_one():
    replay = replay_scene_trial(
        SceneTrialConfig(scene="intersection", index=0, interfaces=("oracle",))
    )
    o = replay.runs["oracle"].steps[0].obstacles[0]
    assert o.rank == 1 and o.across == (0.0, 0.0) and o.half_widths[1] == 0.0
    assert np.isnan(o.errors[2]) and np.isnan(o.errors[3])


def test_without_a_scene_the_config_is_the_crossing_one():
    values = read_all(trial.OPTIONS, {})
    config = trial.config_from(values)
    assert type(config) is TrialConfig
    assert "scene" not in asdict(config) and "combine" not in asdict(config)
    assert type(scene_config_from(values)) is TrialConfig
    values = read_all(trial.OPTIONS, {"scene": "diagonal"})
    scene = scene_config_from(values)
    assert isinstance(scene, SceneTrialConfig) and scene.scene == "diagonal"
    values = read_all(trial.OPTIONS, {"scene": "diagonal", "sigma_p": "0.5"})
    with pytest.raises(UsageError, match="sigma-p"):
        scene_config_from(values)


def test_the_command_prints_each_interface_and_the_obstacle_hit():
    cmd = [sys.executable, "-m", "sim.cli", "trial", "--scene", "diagonal", "--rho", "0.9",
           "--index", "61", "--interface", "independence,oracle"]  # fmt: skip
    table = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=120).stdout
    assert "# scene diagonal, trial 61, interface independence" in table
    assert "first_obstacle_hit=1" in table and "first_obstacle_hit=None" in table
    document = json.loads(
        subprocess.run(
            [*cmd, "--format", "json"], capture_output=True, text=True, check=True, timeout=120
        ).stdout
    )
    outcome = document["interfaces"]["independence"]["outcome"]
    assert outcome["collided"] and outcome["first_obstacle_hit"] == 1
    step = document["interfaces"]["oracle"]["steps"][0]["obstacles"][0]
    assert {"predicted_x", "cov", "q", "committed", "region"} <= set(step)
    assert document["config"]["scene_model"]["name"] == "diagonal"
