"""The tasks of a sweep: a grid point and, for the closed loop, a range of its trials.

A closed-loop grid point is one condition; its trials are split into tasks of at most
`chunk_trials` trials. An open-loop or calibration grid point is one task. A task is a small
frozen dataclass (grid point config, trial range); its result is small: the exact integer
totals of its trials (`ConditionTotals`) or the point's rows, plus the per-trial outcomes
when they are written as a Parquet part. Trials are a pure function of (seed, trial index),
and totals add exactly, so every row is bit-identical across executors, worker counts and
chunk sizes, and equal to the `composim closedloop` row of the same parameters.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sim.model.outcomes import OUTCOME_COLUMNS, ConditionTotals, TrialOutcomes
from sim.parallel.sweepfile import GridPoint, Sweep


@dataclass(frozen=True)
class Task:
    """A unit of work: a grid point and, for the closed loop, a range of its trials.

    Attributes:
        task_id: Zero-padded position in the plan (names the task and part files).
        point: Grid point index.
        experiment: openloop | closedloop | calibration.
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
    for p in sweep.points:
        if sweep.experiment == "closedloop":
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
            with_trials=with_trials and sweep.experiment == "closedloop",
        )
        for i, (p, start, n) in enumerate(spans)
    ]


def trial_conditions(task: Task) -> int:
    """The closed-loop trial-conditions a task runs (0 for the other experiments)."""
    if task.experiment != "closedloop":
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
    c = task.config
    outcomes = None
    if task.experiment == "closedloop":
        from sim.experiments.closedloop import run_closedloop

        result = run_closedloop(c, first_trial=task.first_trial, trials=task.trials)
        (outcomes,) = result.outcomes
        record["totals"] = asdict(ConditionTotals.of(outcomes))
        if not task.with_trials:
            outcomes = None
    elif task.experiment == "openloop":
        from sim.experiments.openloop import run_openloop

        record["rows"] = run_openloop(c)
    else:
        from sim.experiments.calibration import run_calibration_study

        record["rows"] = run_calibration_study(c)
    return TaskResult(record=record, outcomes=outcomes, version=__version__)


TOTALS_FIELDS = tuple(ConditionTotals.__dataclass_fields__)


def _is_count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_scalar(value) -> bool:
    return value is None or isinstance(value, bool | int | float | str)


def check_record(task: Task, point: GridPoint, record, config_hash: str) -> str | None:
    """Why a task record read back from a run directory cannot be trusted, or None.

    A record must be the one this task of this sweep writes: same task, grid point and
    trial range, the sweep's config hash, and results of the right shape. Closed-loop
    totals are non-negative integers that a set of `task.trials` trials of at most
    `max_steps` steps can have; open-loop and calibration rows are one row of plain values
    whose parameters are the grid point's.
    """
    if not isinstance(record, dict):
        return "not a JSON object"
    expected = (task.task_id, task.point, task.first_trial, task.trials, config_hash)
    keys = ("task", "point", "first_trial", "trials", "config_hash")
    for key, value in zip(keys, expected, strict=True):
        if record.get(key) != value or type(record.get(key)) is not type(value):
            return f"its {key} is not this sweep's task's"
    if task.experiment == "closedloop":
        return _check_totals(task, record.get("totals"))
    return _check_rows(point, record.get("rows"))


def _check_totals(task: Task, totals) -> str | None:
    if not isinstance(totals, dict) or set(totals) != set(TOTALS_FIELDS):
        return f"totals: expected the fields {', '.join(TOTALS_FIELDS)}"
    bad = [k for k in TOTALS_FIELDS if not _is_count(totals[k])]
    if bad:
        return f"totals.{bad[0]}: not a non-negative integer"
    t = ConditionTotals(**totals)
    n, top = task.trials, task.config.scenario.max_steps
    consistent = (
        t.trials == n
        and max(t.collisions, t.swept_collisions, t.timeouts) <= n
        and t.steps_sum <= n * top
        and t.stop_steps_sum <= t.steps_sum
        and t.steps_sum >= t.timeouts * top
        # integers in [0, top]: sum^2 <= n sum(x^2) (Cauchy-Schwarz) and sum(x^2) <= top sum
        and t.stop_steps_sum**2 <= n * t.stop_steps_sq_sum <= n * top * t.stop_steps_sum
        and t.steps_sum**2 <= n * t.steps_sq_sum <= n * top * t.steps_sum
    )
    if not consistent:
        return f"totals: not the counts of {n} trials of at most {top} steps"
    return None


def _check_rows(point: GridPoint, rows) -> str | None:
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
    return None


def result_row(sweep: Sweep, point: GridPoint, record_parts: list[dict]) -> dict:
    """The tidy row of a grid point: its parameters, then the experiment's result columns."""
    if sweep.experiment == "closedloop":
        totals = sum((ConditionTotals(**r["totals"]) for r in record_parts), ConditionTotals())
        if totals.trials != point.config.trials:
            raise RuntimeError(f"grid point {point.index}: {totals.trials} trials were summed")
        (condition,) = point.config.conditions()
        result = {
            "rho": condition.rho,
            "interface": condition.interface,
            "alpha": condition.alpha,
            **totals.statistics(point.config.scenario.dt),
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
        **outcomes.columns(point.config.scenario.dt),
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
