"""`composim trial`: one trial by its index, step by step, as a table, JSON or a recording."""

from __future__ import annotations

import sys
from dataclasses import asdict

from sim.cli.columns import STEP_KEYS, TRIAL_COLUMNS
from sim.cli.common import check_format, config_of, log, rrd_path
from sim.experiments import trial
from sim.experiments.closedloop import outcome_dict
from sim.io.formats import to_csv, to_json, to_table


def trial_document(replay) -> dict:
    """The replay as `--format json` writes it: config, world, and each interface's steps."""
    dt = replay.scenario.dt
    return {
        "config": asdict(replay.config),
        "trial": {
            "index": replay.index,
            "obstacle_y0": replay.obstacle_y0,
            "obstacle_speed": replay.obstacle_speed,
        },
        "interfaces": {
            name: {
                "outcome": outcome_dict(run.outcome, 0, dt),
                "steps": [{k: getattr(s, k) for k in STEP_KEYS} for s in run.steps],
            }
            for name, run in replay.runs.items()
        },
    }


def _print_tables(document: dict, fmt: str) -> None:
    config = document["config"]
    for name, entry in document["interfaces"].items():
        rows = entry["steps"]
        if fmt == "csv":
            sys.stdout.write(to_csv([{"interface": name, **r} for r in rows], lists="columns"))
            continue
        print(
            f"# trial {config['index']}, interface {name}, rho {config['rho']:+g}, "
            f"alpha {config['alpha']:g}"
        )
        sys.stdout.write(to_table(rows, TRIAL_COLUMNS))
        o = entry["outcome"]
        print(
            f"outcome: collided={o['collided']} swept_collided={o['swept_collided']} "
            f"first_collision_step={o['first_collision_step']} stop_steps={o['stop_steps']} "
            f"completion_time_s={o['completion_time_s']:g} timed_out={o['timed_out']}\n"
        )


def cmd_trial(args) -> int:
    fmt = check_format(args)
    config = config_of(args, trial.OPTIONS, trial.config_from)
    rrd = rrd_path(args)
    replay = trial.replay_trial(config)
    document = trial_document(replay)
    if fmt == "json":
        sys.stdout.write(to_json(document))
    else:
        _print_tables(document, fmt)
    if rrd is not None:
        from viz.recordings.trial import record_trial

        record_trial(rrd, replay)
        log(f"trial: recording written to {rrd}")
    return 0
