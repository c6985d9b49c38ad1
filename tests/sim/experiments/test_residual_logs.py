"""`closedloop --log-residuals PATH` (SPEC section 11, residual logs) and the audit of them.

- The audit of a simulated Kalman pipeline's log (`composim audit PATH --sigmas
  sigma_p,sigma_v --group-by regime`) finds its hidden correlation: the steady-state
  closed form `kalman_steady_state(dt, q, sigma_z^2).rho` (kalman-crossing and the first
  regime of regimes-crossing), and through a regime switch the row-weighted mean of the
  exact per-step correlation, from a Riccati recursion written here. Each module covers
  95%. The tolerances are 4 standard errors clustered by trial: a trial's rows are
  consecutive steps of one filter, serially correlated (lag-1 about +0.8, which the audit
  warns of), so the audit's own intervals, which assume independent rows, are too narrow
  (measured at 8,000 trials: its rho's standard error is 0.0009 where the clustered one is
  0.0015) and are not used as the tolerance.
- The audit's advice agrees with the closed loop's verdict (see
  `test_audit_recommendation_agrees_with_the_closed_loop`).
- The columns; the _across columns of a scene with errors across a lane (missing where
  an obstacle's across axis is exact); CSV and Parquet hold the same numbers; the logged
  steps are those each trial ran under its rho's first condition, for a scene and for
  the crossing without --scene; the closed loop's output is byte-identical with the
  option; bad paths are refused in one line with exit 2, leaving nothing behind.
"""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from estimators.pipelines import cv_process_noise, cv_transition, kalman_steady_state
from sim.experiments import closedloop
from sim.experiments.residuals import ACROSS_COLUMNS, ALONG_COLUMNS, KEY_COLUMNS
from sim.model.scenefile import load_scene
from sim.options import read_all

TRIALS = "8000"  # per condition: enough for the closed loop's collision counts to differ
BASE = ("--rho", "0", "--interface", "independence,oracle", "--format", "json")
AUDIT = ("--sigmas", "sigma_p,sigma_v", "--group-by", "regime", "--bootstrap", "200")
LEVEL = "0.95"

MIXED_SCENE = """
name = "mixed-across"

[robot]
start = [-3.0, 0.0]
goal = [3.0, 0.0]
speed = 1.0
dt = 0.2
max_steps = 200
radius = 0.5
commit = 0.3
w = 0.15

[[obstacle]]               # a Kalman filter on both lane axes
at = 2.0
heading = 90.0
start = [-4.0, -0.5]
speed = [0.5, 1.0]
w = 0.15
pipeline = "kalman"
sigma_z = [0.3, 0.2]
q = [0.5, 0.2]

[[obstacle]]               # injected errors, exact across its lane
at = 4.0
heading = -90.0
start = [-5.0, -1.0]
speed = [0.5, 1.0]
w = 0.15
sigma_p = [0.30, 0.0]
sigma_v = [0.20, 0.0]
"""


def read_log(path) -> pa.Table:
    """A residual log as pyarrow reads it (CSV: regime as text, empty cells as null)."""
    if str(path).endswith(".parquet"):
        return pq.read_table(path)
    return pacsv.read_csv(
        path, convert_options=pacsv.ConvertOptions(column_types={"regime": pa.string()})
    )


def column(table: pa.Table, name: str) -> np.ndarray:
    return np.asarray(table.column(name).to_numpy(zero_copy_only=False))


def clustered_se(values: np.ndarray, trials: np.ndarray) -> float:
    """The standard error of mean(values) with rows clustered by trial (sandwich form)."""
    _, where = np.unique(trials, return_inverse=True)
    deviation = np.bincount(where, weights=values - values.mean())
    return float(np.sqrt(np.sum(deviation**2)) / values.size)


def correlation_se(z1: np.ndarray, z2: np.ndarray, trials: np.ndarray) -> float:
    """Clustered standard error of the correlation of standardised errors (its influence
    function z1 z2 - r (z1^2 + z2^2) / 2, summed per trial)."""
    r = float(np.mean(z1 * z2))
    return clustered_se(z1 * z2 - 0.5 * r * (z1**2 + z2**2), trials)


def row(document: dict, group: str) -> dict:
    (found,) = [r for r in document["rows"] if r["group"] == group]
    return found


@pytest.fixture(scope="module")
def runs(cli_many, tmp_path_factory):
    """kalman-crossing (CSV log) and regimes-crossing (Parquet log), each also run without
    the option; then the audit of each log by regime."""
    where = tmp_path_factory.mktemp("residual-logs")
    logs = {"kalman": where / "kalman.csv", "regimes": where / "regimes.parquet"}
    scenes = {"kalman": "kalman-crossing", "regimes": "regimes-crossing"}
    commands = []
    for key in logs:
        plain = ("closedloop", "--scene", scenes[key], "--trials", TRIALS, *BASE)
        commands += [(*plain, "--log-residuals", str(logs[key])), plain]
    results = cli_many(commands, workers=2)
    for status, _, err in results:
        assert status == 0, err
    audits = cli_many(
        [("audit", str(logs[k]), *AUDIT, "--format", "json") for k in logs], workers=2
    )
    out = {}
    for i, key in enumerate(logs):
        status, text, err = audits[i]
        assert status == 0, err
        (_, logged, err_logged), (_, plain, _) = results[2 * i], results[2 * i + 1]
        out[key] = {
            "log": logs[key],
            "scene": load_scene(scenes[key]),
            "closedloop": json.loads(logged),
            "stdout": (logged, plain),
            "stderr": err_logged,
            "audit": json.loads(text),
            "table": read_log(logs[key]),
        }
    return out


def standardised(table: pa.Table, mask=None):
    e_p, e_v = column(table, "e_p"), column(table, "e_v")
    z1, z2 = e_p / column(table, "sigma_p"), e_v / column(table, "sigma_v")
    trials = column(table, "trial")
    if mask is None:
        return z1, z2, trials
    return z1[mask], z2[mask], trials[mask]


# ------------------------------------------------------------------ the audit's findings


def test_audit_finds_the_kalman_steady_state_correlation(runs):
    """kalman-crossing: the audited rho is the Riccati closed form within 4 clustered SE,
    and each module's 95% interval covers 95% within 4 clustered SE."""
    run = runs["kalman"]
    scene, table = run["scene"], run["table"]
    o = scene.obstacles[0]
    closed = kalman_steady_state(scene.robot.dt, o.q[0], o.sigma_z[0] ** 2).rho
    audited = row(run["audit"], "base")
    z1, z2, trials = standardised(table)
    se = correlation_se(z1, z2, trials)
    assert abs(audited["rho"] - closed) <= 4 * se, (audited["rho"], closed, se)
    assert audited["p_value_independence"] < 1e-6
    for module, z in (("e_p", z1), ("e_v", z2)):
        coverage = audited["marginal"][module]["coverage"][LEVEL]
        inside = (np.abs(z) <= 1.959963984540054).astype(float)
        assert abs(coverage - 0.95) <= 4 * clustered_se(inside, trials), (module, coverage)
        assert audited["marginal"][module]["sigma_source"] == "reported"
    # the audit saw what the rows are: serially correlated within a trial
    assert any("serially correlated" in w for w in audited["warnings"])


def riccati_correlations(dt, q, r_of_step, steps, r0) -> np.ndarray:
    """The Kalman filter's posterior correlation per step: step 0 in the steady state of
    R = r0, each later step predicted and updated with R = r_of_step(k) (written here,
    apart from the package's schedules)."""
    F, Q = cv_transition(dt), cv_process_noise(dt, q)
    P = kalman_steady_state(dt, q, r0).posterior
    out = np.empty(steps)
    for k in range(steps):
        if k:
            prior = F @ P @ F.T + Q
            gain = prior[:, 0] / (prior[0, 0] + r_of_step(k))
            P = prior - np.outer(gain, prior[0, :])
        out[k] = P[0, 1] / math.sqrt(P[0, 0] * P[1, 1])
    return out


def test_audit_by_regime_through_a_switch(runs):
    """regimes-crossing: "clear" (steps 0-11, the steady state) has the closed form's
    rho; "rain" (steps 12 on, sigma_z doubled) the row-weighted mean of the exact per-step
    correlations through the switch, not rain's steady state; both within 4 clustered SE;
    the audit finds the groups' dependence different; every module covers 95%."""
    run = runs["regimes"]
    scene, table, document = run["scene"], run["table"], run["audit"]
    o, dt = scene.obstacles[0], scene.robot.dt
    (switch,) = [r for r in o.regimes if r.name == "rain"]
    rain_r = switch.sigma_z[0] ** 2
    exact = riccati_correlations(
        dt, o.q[0], lambda k: rain_r if k >= switch.from_step else o.sigma_z[0] ** 2,
        scene.robot.max_steps, o.sigma_z[0] ** 2,
    )  # fmt: skip
    regime, step = column(table, "regime"), column(table, "step")
    assert set(regime) == {"clear", "rain"}
    assert np.array_equal(regime == "rain", step >= switch.from_step)
    clear_closed = kalman_steady_state(dt, o.q[0], o.sigma_z[0] ** 2).rho
    rain_steady = kalman_steady_state(dt, o.q[0], rain_r).rho
    for name, expected in (
        ("clear", clear_closed),
        ("rain", float(np.mean(exact[step[regime == "rain"]]))),
    ):
        z1, z2, trials = standardised(table, regime == name)
        se = correlation_se(z1, z2, trials)
        audited = row(document, name)
        assert abs(audited["rho"] - expected) <= 4 * se, (name, audited["rho"], expected, se)
        for module, z in (("e_p", z1), ("e_v", z2)):
            coverage = audited["marginal"][module]["coverage"][LEVEL]
            inside = (np.abs(z) <= 1.959963984540054).astype(float)
            assert abs(coverage - 0.95) <= 4 * clustered_se(inside, trials), (name, module)
    # the switch's transient lifts rain's correlation measurably above its steady state
    assert row(document, "rain")["rho"] > rain_steady + 0.005
    assert document["homogeneity"]["p_value"] < 1e-6


def test_audit_recommendation_agrees_with_the_closed_loop(runs):
    """The relation tested: when the audit flags a dependence that makes independence
    UNDER-cover (here rho > 0, so the composed interval e_p + h e_v is too narrow), it
    recommends reporting the cross-covariance; in the closed loop, independence then
    plans with too narrow a prediction and collides more often than the oracle, which
    knows the true joint law (paired on matched trials), while the oracle stops longer.
    (A dependence that makes independence OVER-cover, rho < 0, would give the opposite:
    fewer collisions and more waiting; these pipelines make rho > 0 only.)"""
    for key, groups in (("kalman", ("base",)), ("regimes", ("clear", "rain"))):
        run = runs[key]
        for group in (None, *groups):
            audited = row(run["audit"], group)
            assert audited["p_value_independence"] < 0.05, (key, group)
            covered = audited["coverage"]["independence"][LEVEL]
            assert covered < 0.95 - 0.02, (key, group, covered)
            advice = audited["recommendation"]
            assert advice.startswith("report the e_p-e_v cross-covariance"), (key, advice)
        rows = {r["interface"]: r for r in run["closedloop"]["rows"]}
        ind, ora = rows["independence"], rows["oracle"]
        assert ind["collisions"] > ora["collisions"], (key, ind["collisions"], ora["collisions"])
        assert ind["mean_stop_steps"] < ora["mean_stop_steps"], key
        (pair,) = run["closedloop"]["comparisons"]
        assert (pair["interface_a"], pair["interface_b"]) == ("independence", "oracle")
        assert pair["only_a_collided"] > pair["only_b_collided"], (key, pair)
        assert pair["mcnemar_p"] < 0.05, (key, pair)  # measured: 0.009 and 4e-7


# ----------------------------------------------------------------------------- the file


def test_columns_and_rows(runs):
    """The columns in order; one row per trial, step and obstacle (from 1); the global
    trial index; the steps each trial ran; the regime names; the reports per step."""
    run = runs["kalman"]
    table = run["table"]
    with open(run["log"], encoding="utf-8") as f:
        assert f.readline().rstrip("\n") == ",".join((*KEY_COLUMNS, *ALONG_COLUMNS))
    assert table.column_names == [*KEY_COLUMNS, *ALONG_COLUMNS]
    trial, step = column(table, "trial"), column(table, "step")
    assert set(column(table, "obstacle")) == {1}
    assert set(column(table, "rho")) == {0.0}
    assert set(column(table, "regime")) == {"base"}
    assert trial.min() == 0 and trial.max() == int(TRIALS) - 1
    order = np.lexsort((step, trial))
    assert np.array_equal(order, np.arange(trial.size))  # sorted by trial, then step
    counts = np.bincount(trial)
    firsts = np.flatnonzero(np.diff(trial, prepend=-1))
    assert np.all(step[firsts] == 0)
    assert np.array_equal(np.diff(step)[np.diff(trial) == 0], np.ones(trial.size - counts.size))
    # a trial runs at least the 30 steps the robot needs to cover 6 m at 1 m/s, 0.2 s steps
    assert counts.min() >= 30
    o, dt = run["scene"].obstacles[0], run["scene"].robot.dt
    steady = kalman_steady_state(dt, o.q[0], o.sigma_z[0] ** 2).true_posterior
    np.testing.assert_allclose(column(table, "sigma_p"), math.sqrt(steady[0, 0]), rtol=1e-9)
    np.testing.assert_allclose(column(table, "sigma_v"), math.sqrt(steady[1, 1]), rtol=1e-9)
    assert "composim audit" in run["stderr"]


def test_closedloop_output_is_unchanged_by_the_log(runs):
    """With or without --log-residuals, closedloop writes the same bytes on stdout."""
    for run in runs.values():
        logged, plain = run["stdout"]
        assert logged == plain and logged.count("\n") > 1


def test_logged_steps_are_those_of_each_rhos_first_condition():
    """For the crossing without --scene (several rho, through the scene engine on the
    scene `crossing`) and for a scene, each trial of each rho has as many rows as steps
    it ran under that rho's first condition, a row per obstacle; the crossing's errors
    are section 4's law at each rho."""
    cases = {
        "crossing": dict(scene=""),
        "two-lanes": dict(scene="two-lanes"),
    }
    for name, extra in cases.items():
        values = read_all(
            closedloop.OPTIONS,
            {
                "rho": "-0.6,0.6", "interface": "oracle,independence", "alpha": "0.02,0.1",
                "trials": "700", **extra,
            },
        )  # fmt: skip
        config = closedloop.config_from(values)
        log = closedloop.residual_log(config)
        result = closedloop.run_closedloop(config, residuals=log, first_trial=300, trials=400)
        table = log.table()
        rho, trial = column(table, "rho"), column(table, "trial")
        n_obs = log.scene.n_obstacles
        assert list(dict.fromkeys(rho)) == [-0.6, 0.6]
        for r in (-0.6, 0.6):
            index = next(i for i, c in enumerate(result.conditions) if c.rho == r)
            steps = result.outcomes[index].steps
            mine = trial[rho == r]
            assert mine.min() == 300 and mine.max() == 699, name
            counts = np.bincount(mine - 300, minlength=400)
            assert np.array_equal(counts, n_obs * np.asarray(steps)), (name, r)
            if name == "crossing":
                sub = table.filter(pc.equal(table.column("rho"), r))
                z1, z2, trials = standardised(sub)
                se = correlation_se(z1, z2, trials)
                assert abs(float(np.mean(z1 * z2)) - r) <= 4 * se, (r, se)
                assert set(column(sub, "sigma_p")) == {0.30}
                assert set(column(sub, "sigma_v")) == {0.20}


def test_across_columns_and_formats(cli_many, tmp_path):
    """A scene with errors across a lane gives the _across columns, missing for an
    obstacle whose across axis is exact; the CSV and the Parquet log are the same numbers;
    the built-in `diagonal` has them too; the audit reads the across axis."""
    scene = tmp_path / "mixed.toml"
    scene.write_text(MIXED_SCENE, encoding="utf-8")
    common = ("closedloop", "--trials", "300", "--rho", "0.3", "--interface", "independence")
    paths = {
        "csv": tmp_path / "mixed.csv",
        "parquet": tmp_path / "mixed.parquet",
        "diagonal": tmp_path / "diagonal.csv",
    }
    results = cli_many(
        [
            (*common, "--scene", str(scene), "--log-residuals", str(paths["csv"])),
            (*common, "--scene", str(scene), "--log-residuals", str(paths["parquet"])),
            (*common, "--scene", "diagonal", "--log-residuals", str(paths["diagonal"])),
        ]
    )
    for status, _, err in results:
        assert status == 0, err
    every = [*KEY_COLUMNS, *ALONG_COLUMNS, *ACROSS_COLUMNS]
    csv_table, parquet_table = read_log(paths["csv"]), read_log(paths["parquet"])
    assert csv_table.column_names == every and parquet_table.column_names == every
    for name in every:
        a, b = csv_table.column(name), parquet_table.column(name)
        if name == "regime":
            b = b.cast(pa.string())
        assert a.null_count == b.null_count, name
        assert a.to_pylist() == b.to_pylist(), name  # floats equal exactly
    obstacle = column(parquet_table, "obstacle")
    assert set(obstacle) == {1, 2}
    for name in ACROSS_COLUMNS:
        missing = np.asarray(parquet_table.column(name).is_null().to_numpy(zero_copy_only=False))
        assert np.array_equal(missing, obstacle == 2), name
    with open(paths["csv"], encoding="utf-8") as f:
        f.readline()
        second_obstacle = next(line for line in f if line.split(",")[3] == "2")
    assert second_obstacle.rstrip("\n").endswith(",,,,")
    diagonal = read_log(paths["diagonal"])
    assert diagonal.column_names == every
    assert all(diagonal.column(c).null_count == 0 for c in ACROSS_COLUMNS)
    # the across axis audited: obstacle 1's rows (the others dropped as missing)
    audit = (
        "audit", str(paths["parquet"]), "--errors", "e_p_across,e_v_across",
        "--sigmas", "sigma_p_across,sigma_v_across", "--drop-missing",
        "--bootstrap", "0", "--format", "json",
    )  # fmt: skip
    status, text, err = cli_many([audit])[0]
    assert status == 0, err
    audited = json.loads(text)["rows"][0]
    assert audited["n"] == int(np.count_nonzero(obstacle == 1))
    o = load_scene(str(scene)).obstacles[0]
    closed = kalman_steady_state(0.2, o.q[1], o.sigma_z[1] ** 2).rho
    assert abs(audited["rho"] - closed) < 0.1


def test_ten_thousand_trials_log_in_seconds(tmp_path):
    """Logging 10,000 trials of kalman-crossing (recording, the table and the CSV) takes
    seconds: the bound is generous for a loaded machine (measured: about 1 s)."""
    from sim.experiments.residuals import write_residual_log

    values = read_all(
        closedloop.OPTIONS,
        {"rho": "0", "interface": "independence", "trials": "10000", "scene": "kalman-crossing"},
    )
    config = closedloop.config_from(values)
    t0 = time.perf_counter()
    closedloop.run_closedloop(config)
    plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    log = closedloop.residual_log(config)
    closedloop.run_closedloop(config, residuals=log)
    write_residual_log(tmp_path / "r.csv", log.table())
    logged = time.perf_counter() - t0
    assert logged - plain < 20.0, (plain, logged)


# ------------------------------------------------------------------------------ refusals


SMALL = ("closedloop", "--trials", "20", "--rho", "0", "--interface", "independence")


def leftovers(folder) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.endswith(".part"))


def test_refusals(cli_here, tmp_path, assert_usage_error):
    """A bad extension, an existing file without --force, a file that is not composim's
    log even with --force, a directory, a link, a path inside --out, a path the system
    cannot write (under a file, a name too long, its temporary name too long, 15 bytes
    longer): one line, exit 2, before any work (nothing on stdout),
    the target untouched, no temporary file left. With --force composim's own log is
    replaced."""
    foreign = tmp_path / "notes.csv"
    foreign.write_text("a,b\n1,2\n", encoding="utf-8")
    folder = tmp_path / "logs.csv"
    folder.mkdir()
    os.symlink(foreign, tmp_path / "link.csv")
    cases = {
        "no extension": (str(tmp_path / "residuals"), ()),
        "other extension": (str(tmp_path / "residuals.txt"), ()),
        "a directory": (str(tmp_path), ()),
        "a directory with the extension": (str(folder), ("--force",)),
        "exists": (str(foreign), ()),
        "foreign with --force": (str(foreign), ("--force",)),
        "a link": (str(tmp_path / "link.csv"), ("--force",)),
        "inside --out": (str(tmp_path / "run" / "r.csv"), ("--out", str(tmp_path / "run"))),
        "under a file": (str(foreign / "r.csv"), ()),
        "a name too long": (str(tmp_path / ("c" * 300 + ".csv")), ()),
        "a temporary name too long": (str(tmp_path / ("c" * 246 + ".csv")), ()),
    }
    for name, (path, extra) in cases.items():
        status, out, err = cli_here(*SMALL, "--log-residuals", path, *extra)
        assert_usage_error(status, out, err)
        assert "--log-residuals" in err or "already exists" in err, (name, err)
    assert foreign.read_text(encoding="utf-8") == "a,b\n1,2\n"
    assert not (tmp_path / "residuals").exists() and not (tmp_path / "residuals.txt").exists()
    assert not (tmp_path / "run").exists()
    assert leftovers(tmp_path) == []
    mine = tmp_path / "mine.parquet"
    assert cli_here(*SMALL, "--log-residuals", mine)[0] == 0
    first = pq.read_table(mine)
    status, out, err = cli_here(*SMALL, "--log-residuals", mine)
    assert_usage_error(status, out, err)
    assert "already exists (use --force" in err
    status, _, err = cli_here(*SMALL, "--seed", "7", "--log-residuals", mine, "--force")
    assert status == 0, err
    assert not pq.read_table(mine).equals(first)  # replaced: another seed's errors
    # a Parquet file that is not a residual log is not replaced
    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"x": [1.0]}), other)
    status, out, err = cli_here(*SMALL, "--log-residuals", other, "--force")
    assert_usage_error(status, out, err)
    assert pq.read_table(other).column_names == ["x"]
    assert leftovers(tmp_path) == []
