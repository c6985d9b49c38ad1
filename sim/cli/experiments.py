"""`composim openloop`, `composim calibration` and `composim closedloop`."""

from __future__ import annotations

import os
import sys
import time
import warnings
from dataclasses import asdict

from sim import options as opt
from sim.cli.columns import (
    CALIBRATION_COLUMNS,
    CLOSEDLOOP_COLUMNS,
    OBSTACLE_COLUMNS,
    openloop_columns,
)
from sim.cli.common import (
    check_format,
    config_of,
    emit,
    log,
    open_run,
    progress,
    rrd_path,
    write_summaries,
)
from sim.errors import UsageError
from sim.experiments import calibration, closedloop, openloop
from sim.io.formats import to_csv, to_table


def cmd_openloop(args) -> int:
    check_format(args)
    config = config_of(args, openloop.OPTIONS, openloop.config_from)
    if getattr(args, "rrd", None) is not None and isinstance(config, openloop.SceneOpenLoopConfig):
        raise UsageError("--rrd: the open-loop recording plots one lane; not with --scene")
    rrd = rrd_path(args)
    run = open_run(args, "openloop", config.as_dict())
    t0 = time.perf_counter()
    rows = openloop.run_openloop(config)
    log(f"openloop: {len(rows)} rows in {time.perf_counter() - t0:.2f} s")
    document = {"config": config.as_dict(), "rows": rows}
    emit(args, document, openloop_columns(config))
    if rrd is not None:
        from viz.recordings.batch import record_openloop

        record_openloop(rrd, config, rows)
    if run is not None:
        write_summaries(run, rows, openloop_columns(config))
        run.timing("openloop", time.perf_counter() - t0)
        run.finish()
    return 0


def cmd_calibration(args) -> int:
    check_format(args)
    config = config_of(args, calibration.OPTIONS, calibration.config_from)
    run = open_run(args, "calibration", asdict(config))
    t0 = time.perf_counter()
    rows = calibration.run_calibration_study(config)
    log(f"calibration: {len(rows)} rows in {time.perf_counter() - t0:.2f} s")
    emit(args, {"config": asdict(config), "rows": rows}, CALIBRATION_COLUMNS)
    if run is not None:
        write_summaries(run, rows, CALIBRATION_COLUMNS)
        run.timing("calibration", time.perf_counter() - t0)
        run.finish()
    return 0


def cmd_closedloop(args) -> int:
    check_format(args)
    config = config_of(args, closedloop.OPTIONS, closedloop.config_from)
    n_record = opt.number("--record-collisions", args.record_collisions, lo=0, kind=int)
    if n_record and not args.out:
        raise UsageError("--record-collisions needs --out DIR (recordings go to DIR/recordings/)")
    rrd = rrd_path(args)
    log_path = residual_log_path(args, rrd)
    residuals = None if log_path is None else closedloop.residual_log(config)
    run = open_run(args, "closedloop", config.as_dict())
    t0 = time.perf_counter()
    result = closedloop.run_closedloop(
        config, progress=progress("closedloop", config.trials), residuals=residuals
    )
    elapsed = time.perf_counter() - t0
    n_runs = config.trials * len(result.conditions)
    log(f"closedloop: {n_runs} trial-conditions in {elapsed:.2f} s ({config.engine} engine)")
    if residuals is not None:
        from sim.experiments.residuals import write_residual_log

        t1 = time.perf_counter()
        table = residuals.table()
        write_residual_log(log_path, table)
        log(
            f"closedloop: wrote {table.num_rows} residual rows to {log_path} in "
            f"{time.perf_counter() - t1:.2f} s; audit them with:"
        )
        group = "regime" if len(set(config.rho)) == 1 else "rho"  # rows of one rho each
        log(f"  composim audit {log_path} --sigmas sigma_p,sigma_v --group-by {group}")
    document = closedloop.closedloop_document(config, result)
    emit(args, document, CLOSEDLOOP_COLUMNS)
    if "obstacles" in document and args.format == "table":
        sys.stdout.write("\n" + to_table(document["obstacles"], OBSTACLE_COLUMNS))
    if rrd is not None:
        from viz.recordings.batch import record_closedloop

        record_closedloop(rrd, config, document["rows"])
    if run is not None:
        run.write_parquet("trials.parquet", closedloop.trials_table(config, result))
        if "obstacles" in document:
            run.write_text("obstacles.csv", to_csv(document["obstacles"], lists="columns"))
        run.timing("closedloop", elapsed)
        extra = ""
        if n_record:
            listed = record_collisions(run, config, result, n_record)
            extra = "\n## Recorded collisions\n\n" + (
                "\n".join(f"- trial {k}: `{p}`" for k, p in listed) if listed else "none\n"
            )
        write_summaries(run, document["rows"], CLOSEDLOOP_COLUMNS, extra)
        run.finish()
    return 0


def residual_log_path(args, rrd):
    """The checked --log-residuals path, or None (refused before any work, one line)."""
    text = getattr(args, "log_residuals", None)
    if text is None:
        return None
    from sim.experiments.residuals import OPTION, check_log_path

    path = check_log_path(text, force=args.force, out=args.out)
    if rrd is not None and os.path.abspath(path) == os.path.abspath(rrd):
        raise UsageError(f"{OPTION}: '{path}' is also the recording of --rrd")
    return path


def failure_file_name(rho: float, alpha: float, index: int, trials: int) -> str:
    """Relative path of a recorded collision.

    E.g. recordings/collision_rho+0.9_alpha0.05_trial00123.rrd (at least 5 digits).
    """
    digits = max(5, len(str(max(trials - 1, 0))))
    return f"recordings/collision_rho{rho:+g}_alpha{alpha:g}_trial{index:0{digits}d}.rrd"


def record_collisions(run, config, result, n: int) -> list[tuple[int, str]]:
    """Replay and record the first `n` collided trials of the batch, `n` in all.

    A trial is listed when any interface collided in it; the batch's collided trials are
    taken in its order (rho, then alpha, as given; trial index within each), so that at
    most `n` files are written whatever the grid. Each is replayed in the
    pymunk world under every interface of the config (one recording holding them all) and
    written under the run directory's recordings/.

    Returns:
        (trial index, path relative to the run directory) of every recording written.
    """
    replay_of, record = _trial_recorder(config)
    listed = []
    collided = [
        (rho, alpha, int(index))
        for (rho, alpha), indices in closedloop.collided_indices(config, result).items()
        for index in indices
    ]
    for rho, alpha, index in collided[:n]:
        replay = replay_of(rho, alpha, index)
        if not any(bool(r.outcome.collided[0]) for r in replay.runs.values()):
            warnings.warn(
                f"trial {index} (rho {rho:+g}, alpha {alpha:g}) collided in the batch "
                "but not in its pymunk replay",
                RuntimeWarning,
                stacklevel=2,
            )
        name = failure_file_name(rho, alpha, index, config.trials)
        record(run.file(name), replay)
        run.add(name)
        listed.append((index, name))
    return listed


def _trial_recorder(config):
    """(replay of trial (rho, alpha, index) of the batch, its recorder): a crossing's, or
    with --scene the scene's (under the batch's combination)."""
    from sim.experiments.trial import TrialConfig

    if not config.scene:
        from sim.experiments.trial import replay_trial
        from viz.recordings.trial import record_trial

        def replay(rho, alpha, index):
            trial = TrialConfig.of_closedloop(config, rho=rho, alpha=alpha, index=index)
            return replay_trial(trial)

        return replay, record_trial
    from dataclasses import replace

    from sim.experiments.scene_trial import SceneTrialConfig, replay_scene_trial
    from viz.recordings.scene_trial import record_scene_trial

    def replay_scene(rho, alpha, index):
        base = TrialConfig.of_closedloop(config, rho=rho, alpha=alpha, index=index)
        fields = {k: getattr(base, k) for k in TrialConfig.__dataclass_fields__}
        trial = replace(SceneTrialConfig(**fields), scene=config.scene, combine=config.combine)
        return replay_scene_trial(trial)

    return replay_scene, record_scene_trial
