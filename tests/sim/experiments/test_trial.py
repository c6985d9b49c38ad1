"""Replaying one trial by its index reproduces that trial of a batch exactly (SPEC section 6)."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from sim.engines import EngineModel, run_batch
from sim.experiments.trial import TrialConfig, replay_trial
from sim.model.deployment import Condition
from sim.model.randomness import TrialDraws
from sim.model.scenario import PAPER_SCENARIO

TRIALS = 3000
OUTCOME_KEYS = (
    "collided",
    "swept_collided",
    "first_collision_step",
    "stop_steps",
    "completion_time_s",
    "timed_out",
)
MODEL = dict(sigma_p=0.3, sigma_v=0.2, radius=0.5, n_cal=1000)


@pytest.fixture(scope="module")
def batch_table(tmp_path_factory):
    """trials.parquet of `composim closedloop` at rho = 0.9, independence, 3000 trials."""
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("trial") / "run"
    cmd = [
        sys.executable,
        "-m",
        "sim.cli",
        "closedloop",
        "--trials",
        str(TRIALS),
        "--rho",
        "0.9",
        "--interface",
        "independence",
        "--out",
        str(out),
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    return pq.read_table(out / "trials.parquet").to_pydict()


def picked_trials(table):
    """Two collided trials, two clean ones (one with stops, one past the first 1024-block)."""
    collided = [k for k in range(TRIALS) if table["collided"][k]]
    clean = [k for k in range(TRIALS) if not table["collided"][k]]
    assert len(collided) >= 2, "expected collisions at rho = 0.9 under independence"
    stopped = next(k for k in clean if table["stop_steps"][k] > 0)
    late = next(k for k in clean if k > 1024)
    return [collided[0], collided[-1], stopped, late]


def test_cli_trial_equals_its_batch_row(cli_here, batch_table):
    """`composim trial --index K --format json` gives row K of the batch's trials.parquet,
    for trials that collided and trials that did not."""
    for k in picked_trials(batch_table):
        status, out, err = cli_here(
            "trial",
            "--index",
            str(k),
            "--rho",
            "0.9",
            "--interface",
            "independence",
            "--trials",
            str(TRIALS),
            "--format",
            "json",
        )
        assert status == 0, err
        outcome = json.loads(out)["interfaces"]["independence"]["outcome"]
        row = {key: batch_table[key][k] for key in OUTCOME_KEYS}
        assert outcome == row, k
        assert batch_table["trial"][k] == k


@pytest.mark.parametrize("rho", [0.9, -0.6])
def test_replay_equals_batch_for_every_interface(rho):
    """replay_trial(K) in the pymunk world equals trial K of run_batch, for every interface."""
    names = ["independence", "empirical", "oracle", "robust", "budget:0.5"]
    conditions = [Condition(rho, n, 0.05) for n in names]
    full = run_batch(conditions, 2100, model=EngineModel(seed=99, scenario=PAPER_SCENARIO, **MODEL))
    picks = {0, 1023, 1024, 2099}
    for o in full:  # add collided trials where there are some
        picks.update(np.flatnonzero(o.collided)[:2].tolist())
    for k in sorted(picks):
        replay = replay_trial(
            TrialConfig(index=k, rho=rho, interfaces=tuple(names), alpha=0.05, seed=99, **MODEL)
        )
        for name, o in zip(names, full, strict=True):
            assert replay.runs[name].outcome.equals(o.take(slice(k, k + 1))), (k, name)


def test_trial_document(cli):
    """JSON of a trial: the world of index K, the paper's four interfaces by default, one record
    per step, and the index does not depend on --trials (the batch it belongs to)."""
    args = ("trial", "--index", "1500", "--rho=-0.3", "--format", "json", "--seed", "5")
    status, out, err = cli(*args, "--trials", "2000")
    assert status == 0, err
    doc = json.loads(out)
    draws = TrialDraws(5, 1500, 1501, PAPER_SCENARIO)
    assert doc["trial"]["obstacle_y0"] == float(draws.obstacle_y0[0])
    assert doc["trial"]["obstacle_speed"] == float(draws.obstacle_speed[0])
    assert list(doc["interfaces"]) == ["independence", "empirical", "oracle", "robust"]
    for entry in doc["interfaces"].values():
        steps, outcome = entry["steps"], entry["outcome"]
        assert [s["step"] for s in steps] == list(range(len(steps)))
        assert outcome["completion_time_s"] == pytest.approx(0.2 * len(steps), abs=1e-9)
        assert outcome["stop_steps"] == sum(not s["go"] for s in steps)
    status, other, _ = cli(*args, "--trials", "30000")
    assert status == 0
    again = json.loads(other)
    assert again["trial"] == doc["trial"] and again["interfaces"] == doc["interfaces"]


def test_trial_table_prints_steps_and_outcome(cli):
    """The table format shows one line per step and the outcome of each interface."""
    status, out, err = cli("trial", "--index", "3", "--interface", "oracle", "--rho", "0.9")
    assert status == 0, err
    assert "# trial 3, interface oracle" in out
    assert "outcome: collided=" in out
    decisions = [line.split()[-1] for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert decisions and set(decisions) <= {"go", "STOP"}


def test_replay_equals_batch_on_swept_only_collisions():
    """Trials whose path clipped the box within a step but never ended a step inside it
    (swept, not discrete collisions) replay exactly too."""
    conditions = [Condition(rho, "independence", 0.10) for rho in (0.9, 0.0)]
    model = EngineModel(seed=20260719, scenario=PAPER_SCENARIO, **MODEL)
    full = run_batch(conditions, 30_000, model=model)
    checked = 0
    for c, o in zip(conditions, full, strict=True):
        for k in np.flatnonzero(o.swept_collided & ~o.collided)[:3].tolist():
            trial = TrialConfig(
                index=k, rho=c.rho, interfaces=(c.interface,), alpha=c.alpha, **MODEL
            )
            replay = replay_trial(trial)
            assert replay.runs[c.interface].outcome.equals(o.take(slice(k, k + 1))), (c, k)
            checked += 1
    assert checked >= 2
