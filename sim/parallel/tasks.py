"""The tasks of a sweep: a grid point and, for the closed loop, a range of its trials.

How a grid point runs is its experiment's registry entry (`sim.experiments.registry`). A
closed-loop grid point (an experiment whose trials are split) is one condition; its trials
are split into tasks of at most `chunk_trials` trials. An open-loop or calibration grid
point (an experiment of rows) is one task. A task is a small
frozen dataclass (grid point config, trial range); its result is small: the exact integer
totals of its trials (`ConditionTotals`) or the point's rows, plus the per-trial outcomes
when they are written as a Parquet part. Trials are a pure function of (seed, trial index),
and totals add exactly, so every row is bit-identical across executors, worker counts and
chunk sizes, and equal to the `composim closedloop` row of the same parameters.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np

from sim.experiments.registry import sweepable
from sim.experiments.rows import is_count
from sim.model.outcomes import OUTCOME_COLUMNS, ConditionTotals, TrialOutcomes
from sim.parallel.sweepfile import GridPoint, Sweep


@dataclass(frozen=True)
class Task:
    """A unit of work: a grid point and, for the closed loop, a range of its trials.

    Attributes:
        task_id: Zero-padded position in the plan (names the task and part files).
        point: Grid point index.
        experiment: The name of a sweepable experiment of the registry.
        config: The grid point's single-condition config.
        first_trial: First trial index of the range (closed loop).
        trials: Trials in the range (closed loop; 0 for a whole-point task).
        with_trials: Return the per-trial outcomes (for the Parquet part).
    """

    task_id: str
    point: int
    experiment: str
    config: object
    first_trial: int = 0
    trials: int = 0
    with_trials: bool = True


@dataclass(frozen=True)
class TaskResult:
    """What a task sends back: small, JSON-able, plus the outcomes for a part if asked.

    Attributes:
        record: task id, point, trial range, and `totals` (closed loop) or `rows`.
        outcomes: Per-trial outcomes of the range (closed loop with parts), else None.
        version: composim version of the worker that ran it.
    """

    record: dict
    outcomes: TrialOutcomes | None
    version: str


def plan_tasks(sweep: Sweep, chunk_trials: int, with_trials: bool = True) -> list[Task]:
    """Every task of the sweep in grid order (closed-loop points split into chunks)."""
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    spans: list[tuple[GridPoint, int, int]] = []
    per_trial = splits_trials(sweep.experiment)
    for p in sweep.points:
        if per_trial:
            n = p.config.trials
            spans.extend((p, s, min(chunk_trials, n - s)) for s in range(0, n, chunk_trials))
        else:
            spans.append((p, 0, 0))
    width = max(5, len(str(len(spans) - 1)))
    return [
        Task(
            task_id=f"{i:0{width}d}",
            point=p.index,
            experiment=sweep.experiment,
            config=p.config,
            first_trial=start,
            trials=n,
            with_trials=with_trials and per_trial,
        )
        for i, (p, start, n) in enumerate(spans)
    ]


def splits_trials(experiment: str) -> bool:
    """Whether a grid point of `experiment` is split into tasks of trials (closed loop)."""
    return sweepable()[experiment].sweep.per_trial


def trial_conditions(task: Task) -> int:
    """The closed-loop trial-conditions a task runs (0 for the other experiments)."""
    if not splits_trials(task.experiment):
        return 0
    return task.trials * len(task.config.conditions())


def execute_task(task: Task, compiled: bool = False) -> TaskResult:
    """Run one task (in any process: its result depends on nothing but the task).

    Args:
        compiled: Load the compiled kernel first (see `load_compiled_kernel`): the process
            runs enough tasks for the load to pay. The result is the same either way.
    """
    from sim import __version__

    if compiled:
        from sim.engines.run import load_compiled_kernel

        load_compiled_kernel()

    record = {
        "task": task.task_id,
        "point": task.point,
        "first_trial": task.first_trial,
        "trials": task.trials,
    }
    experiment = sweepable()[task.experiment]
    run = experiment.runner()
    outcomes = None
    if experiment.sweep.per_trial:
        result = run(task.config, first_trial=task.first_trial, trials=task.trials)
        (outcomes,) = result.outcomes
        record["totals"] = asdict(ConditionTotals.of(outcomes))
        if not task.with_trials:
            outcomes = None
    else:
        record["rows"] = run(task.config)
    return TaskResult(record=record, outcomes=outcomes, version=__version__)


TOTALS_FIELDS = tuple(ConditionTotals.__dataclass_fields__)


def _is_scalar(value) -> bool:
    return value is None or isinstance(value, bool | int | float | str)


def check_record(task: Task, point: GridPoint, record, config_hash: str) -> str | None:
    """Why a task record read back from a run directory cannot be trusted, or None.

    A record must be the one this task of this sweep writes: same task, grid point and
    trial range, the sweep's config hash, and results of the right shape. Closed-loop
    totals must be counts that `task.trials` trials of the scenario can have, every
    relation between them holding (`check_totals`); open-loop and calibration rows are one
    row of plain values whose parameters are the grid point's, and which the experiment's
    own check accepts (its columns, and shares, probabilities and correlations in their
    ranges: `Experiment.check_row`).
    """
    if not isinstance(record, dict):
        return "not a JSON object"
    expected = (task.task_id, task.point, task.first_trial, task.trials, config_hash)
    keys = ("task", "point", "first_trial", "trials", "config_hash")
    for key, value in zip(keys, expected, strict=True):
        if record.get(key) != value or type(record.get(key)) is not type(value):
            return f"its {key} is not this sweep's task's"
    if splits_trials(task.experiment):
        return _check_totals(task, record.get("totals"))
    return _check_rows(task, point, record.get("rows"))


@functools.lru_cache(maxsize=64)
def moves_to_goal(scenario) -> int | None:
    """Moves the robot needs from its start to the goal, as the engines move it (the same
    float additions, `sim.engines.compiled.robot_positions`), or None when max_steps moves
    do not reach it (then every trial times out). At least 1: a scenario's goal lies
    ahead of its start (`CrossingScenario`)."""
    x, step = float(scenario.robot_start_x), scenario.step_length
    for moves in range(scenario.max_steps + 1):
        if scenario.reached_goal(x):
            return moves
        x += step
    return None


def _fewest_squares(total: int, count: int) -> int:
    """The least sum of squares of `count` integers that add up to `total` (all equal
    but for one unit: floor and ceiling of the mean)."""
    if count == 0:
        return 0
    q, r = divmod(total, count)
    return (count - r) * q * q + r * (q + 1) * (q + 1)


def _most_squares(total: int, count: int, lo: int, hi: int) -> int:
    """The largest sum of squares of `count` integers in [lo, hi] that add up to `total`
    (all at an end of the range but one)."""
    if count == 0 or hi == lo:
        return count * lo * lo
    k, r = divmod(total - count * lo, hi - lo)
    if k >= count:
        return count * hi * hi
    return k * hi * hi + (lo + r) ** 2 + (count - k - 1) * lo * lo


def _sums_problem(total: int, squares: int, count: int, lo: int, hi: int) -> str | None:
    """Why `total` and `squares` cannot be the sum and the sum of squares of `count`
    integers in [lo, hi], or None."""
    if not count * lo <= total <= count * hi:
        return f"a sum {total} outside [{count * lo}, {count * hi}]"
    if not _fewest_squares(total, count) <= squares <= _most_squares(total, count, lo, hi):
        return f"a sum of squares {squares} that no such integers of sum {total} have"
    if (squares - total) % 2:  # x^2 - x = x (x - 1) is even
        return f"a sum of squares {squares} and a sum {total} that differ by an odd number"
    return None


def check_totals(totals, trials: int, scenario) -> str | None:
    """Why `totals` cannot be the `ConditionTotals` of `trials` trials of `scenario`, or
    None: every relation that holds between the counts of real trials is checked.

    Per trial (SPEC section 4, `sim.engines.step.run_trials`): each step is a stop or a
    move, and the robot is at the goal after exactly N moves (`moves_to_goal`). So a trial
    that arrives takes stop_steps + N steps, N to T = max_steps, and one that times out
    takes T steps with T - stop_steps < N moves, so it stops T - N + 1 to T times; a trial
    that collides after a move also overlaps during that step (swept), so collisions <=
    swept collisions <= trials, and timeouts <= trials. With O timeouts, the step sums less
    the timeouts' O T (and O T^2) are the sums of the arrivals' steps, and the stop sums
    less the arrivals' (their steps less N each) are the timeouts'; each part's sum and sum
    of squares must be those of so many integers in its range (the sum in range, the sum of
    squares between its least and largest for that sum, and of the sum's parity).
    """
    if not isinstance(totals, dict) or set(totals) != set(TOTALS_FIELDS):
        return f"totals: expected the fields {', '.join(TOTALS_FIELDS)}"
    bad = [k for k in TOTALS_FIELDS if not is_count(totals[k])]
    if bad:
        return f"totals.{bad[0]}: not a non-negative integer"
    t = ConditionTotals(**totals)
    n, top = trials, scenario.max_steps
    if t.trials != n:
        return f"totals.trials is {t.trials}, the task has {n} trials"
    for key in ("swept_collisions", "timeouts"):
        if getattr(t, key) > n:
            return f"totals.{key} is {getattr(t, key)}, more than the {n} trials"
    if t.collisions > t.swept_collisions:
        return (
            f"totals.collisions {t.collisions} exceed totals.swept_collisions "
            f"{t.swept_collisions} (a trial that collides after a move overlaps during it)"
        )
    moves = moves_to_goal(scenario)
    timeouts, arrivals = t.timeouts, n - t.timeouts
    if moves is None:  # the goal is beyond max_steps moves
        if arrivals:
            return (
                f"totals.timeouts is {timeouts} of {n}, but {top} steps do not reach the "
                "goal: every trial times out"
            )
        moves = top + 1
    steps = t.steps_sum - timeouts * top
    steps_sq = t.steps_sq_sum - timeouts * top * top
    why = _sums_problem(steps, steps_sq, arrivals, moves, top)
    if why is not None:
        return (
            f"totals: steps_sum {t.steps_sum} and steps_sq_sum {t.steps_sq_sum} less the "
            f"{timeouts} timeouts' {top} steps each leave, for {arrivals} arrivals of "
            f"{moves} to {top} steps each, {why}"
        )
    stops = t.stop_steps_sum - (steps - arrivals * moves)
    stops_sq = t.stop_steps_sq_sum - (steps_sq - 2 * moves * steps + arrivals * moves * moves)
    lo = max(top - moves + 1, 0)
    why = _sums_problem(stops, stops_sq, timeouts, lo, top)
    if why is not None:
        return (
            f"totals: stop_steps_sum {t.stop_steps_sum} and stop_steps_sq_sum "
            f"{t.stop_steps_sq_sum} less the arrivals' (their steps less {moves} moves each) "
            f"leave, for {timeouts} timeouts of {lo} to {top} stops each, {why}"
        )
    return None


def _check_totals(task: Task, totals) -> str | None:
    return check_totals(totals, task.trials, task.config.scenario)


def _check_rows(task: Task, point: GridPoint, rows) -> str | None:
    if not (isinstance(rows, list) and len(rows) == 1 and isinstance(rows[0], dict)):
        return "rows: expected one row"
    (row,) = rows
    for key, value in row.items():
        nested = isinstance(value, dict) and all(
            isinstance(k, str) and _is_scalar(v) for k, v in value.items()
        )
        if not isinstance(key, str) or not (_is_scalar(value) or nested):
            return f"rows: '{key}' is not a plain value"
    for key, value in point.params.items():
        if key in row and row[key] != value:
            return f"rows: its {key} is not the grid point's"
    return sweepable()[task.experiment].check_row(point.config, row)


def result_row(sweep: Sweep, point: GridPoint, record_parts: list[dict]) -> dict:
    """The tidy row of a grid point: its parameters, then the experiment's result columns."""
    if splits_trials(sweep.experiment):
        totals = sum((ConditionTotals(**r["totals"]) for r in record_parts), ConditionTotals())
        if totals.trials != point.config.trials:
            raise RuntimeError(f"grid point {point.index}: {totals.trials} trials were summed")
        (condition,) = point.config.conditions()
        result = {
            "rho": condition.rho,
            "interface": condition.interface,
            "alpha": condition.alpha,
            **totals.statistics(point.config.dt),
        }
    else:
        ((result,),) = (r["rows"] for r in record_parts)
    row = dict(point.params)
    row.update({k: v for k, v in result.items() if k not in row})
    return row


TRIAL_COLUMNS = ("rho", "interface", "alpha", "trial", *OUTCOME_COLUMNS)


def trial_part(sweep: Sweep, task: Task, outcomes: TrialOutcomes):
    """The per-trial Parquet table of a closed-loop task (a part of the sweep's trials)."""
    import pyarrow as pa

    point = sweep.points[task.point]
    n = len(outcomes)

    def constant(key: str, value):
        if isinstance(value, str):
            return pa.DictionaryArray.from_arrays(
                pa.array(np.zeros(n, dtype=np.int32)), pa.array([value])
            )
        if isinstance(value, int):
            return pa.array(np.full(n, value, dtype=np.int64))
        return pa.array(np.full(n, float(value)))

    columns = {
        "rho": constant("rho", point.params["rho"]),
        "interface": constant("interface", point.params["interface"]),
        "alpha": constant("alpha", point.params["alpha"]),
        "trial": pa.array(np.arange(task.first_trial, task.first_trial + n, dtype=np.int64)),
        **outcomes.columns(point.config.dt),
    }
    for key in sweep.varying:
        if key not in columns:
            columns[key] = constant(key, point.params[key])
    return pa.table(columns)


def part_columns(sweep: Sweep) -> list[str]:
    """The column names of every trial part of a closed-loop sweep, in order."""
    fixed = [*TRIAL_COLUMNS]
    return fixed + [k for k in sweep.varying if k not in fixed]


def parquet_bytes(table) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


def results_table(flat_rows: list[dict]):
    """The tidy results as a pyarrow Table (columns in first-seen order, as the CSV)."""
    import pyarrow as pa

    columns: list[str] = []
    for r in flat_rows:
        columns.extend(k for k in r if k not in columns)
    return pa.table({c: pa.array([r.get(c) for r in flat_rows]) for c in columns})
