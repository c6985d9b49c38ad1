"""`composim scenes`: the scene study, its tables, figures and recordings."""

from __future__ import annotations

import time

from planners.base import DEFAULT_PLANNER
from sim import options as opt
from sim.cli.columns import maybe
from sim.cli.common import check_format, config_of, emit, log, open_run, progress
from sim.experiments import scenes
from sim.io.formats import fixed, percent, to_csv, to_json, to_table
from sim.parallel.pool import pool_for

COLUMNS = [
    ("scene", lambda r: r["scene"]),
    ("N", lambda r: str(r["obstacles"])),
    ("rho", lambda r: f"{r['rho']:+.2f}"),
    ("interface", lambda r: r["interface"]),
    ("combine", lambda r: r["combine"]),
    ("coll/10k", lambda r: fixed(1)(r["collisions_per_10k"])),
    ("±se", lambda r: fixed(1)(r["collisions_per_10k_se"])),
    ("stop steps", lambda r: fixed(2)(r["mean_stop_steps"])),
    ("timeouts", lambda r: str(r["timeouts"])),
    ("go risk", lambda r: maybe(percent, r["mean_go_risk"])),
    ("hits by obstacle", lambda r: " ".join(str(c) for c in r["obstacle_collisions"])),
]


def headline(rows: list[dict]) -> str:
    """The study's finding in numbers, one paragraph (Markdown)."""
    by = {(r["scene"], r["rho"], r["interface"], r["combine"]): r for r in rows}
    rhos = sorted({r["rho"] for r in rows})
    combine = rows[0]["combine"]
    parts = []
    if {"independence", "oracle"} <= {r["interface"] for r in rows}:
        high, low = rhos[-1], rhos[0]
        for scene in dict.fromkeys(r["scene"] for r in rows):
            ind, ora = (
                by[(scene, high, "independence", combine)],
                by[(scene, high, "oracle", combine)],
            )
            ind_low = by[(scene, low, "independence", combine)]
            ora_low = by[(scene, low, "oracle", combine)]
            parts.append(
                f"{scene}: at rho = {high:+g} independence collides "
                f"{ind['collisions_per_10k']:.1f} per 10k against the oracle's "
                f"{ora['collisions_per_10k']:.1f}; at rho = {low:+g} it stops "
                f"{ind_low['mean_stop_steps']:.2f} steps against "
                f"{ora_low['mean_stop_steps']:.2f}"
            )
    combines = list(dict.fromkeys(r["combine"] for r in rows))
    text = "; ".join(parts) + "." if parts else ""
    if len(combines) > 1:
        a, b = combines[0], combines[1]
        more = [
            r["mean_stop_steps"] - by[(r["scene"], r["rho"], r["interface"], a)]["mean_stop_steps"]
            for r in rows
            if r["combine"] == b and r["obstacles"] > 1
        ]
        if more:
            text += (
                f" With several obstacles, `{b}` stops {min(more):+.2f} to {max(more):+.2f} "
                f"steps more than `{a}` on the same trials."
            )
    return text


def summary_markdown(rows: list[dict], config) -> str:
    table = to_table(rows, COLUMNS)
    planner = "" if config.planner == DEFAULT_PLANNER else f", planner {config.planner}"
    return (
        f"# composim scenes\n\n{headline(rows)}\n\n{config.trials} matched trials per "
        f"condition, alpha = {config.alpha:g}{planner}.\n\n```\n{table}```\n"
    )


def cmd_scenes(args) -> int:
    check_format(args)
    config = config_of(args, scenes.OPTIONS, scenes.config_from)
    workers = opt.number("--workers", args.workers, lo=1, hi=64, kind=int)
    run = open_run(args, "scenes", config.as_dict())
    t0 = time.perf_counter()
    total = config.trials * len(config.scenes)
    with pool_for(workers) as executor:
        study = scenes.run_scenes(config, executor.submit, progress("scenes", total))
    elapsed = time.perf_counter() - t0
    n = total * len(study.conditions)
    log(f"scenes: {n} trial-conditions in {elapsed:.2f} s ({workers} workers)")
    rows = scenes.study_rows(study)
    document = {"config": config.as_dict(), "rows": rows}
    emit(args, document, COLUMNS)
    if run is not None:
        write_study(run, study, config, document)
        run.timing("scenes", elapsed)
        run.finish()
    return 0


def write_study(run, study, config, document: dict) -> None:
    """results.json, scenes.csv, scenes.md, trials.parquet, the figures, the recordings."""
    from viz.figures.scenes import render_scene_figures

    rows = document["rows"]
    run.write_text("results.json", to_json(document))
    run.write_text("scenes.csv", to_csv(rows, lists="columns"))
    run.write_text("scenes.md", summary_markdown(rows, config))
    run.write_parquet("trials.parquet", scenes.trials_table(study))
    for name, data in render_scene_figures(rows).items():
        run.write_bytes(f"figures/{name}", data)
    record_telling_trials(run, study, config)


def record_telling_trials(run, study, config) -> None:
    """recordings/<scene>_trial<index>.rrd: each scene's telling trial
    (`scenes.telling_trials`), replayed in the pymunk world under every interface."""
    from sim.experiments.scene_trial import SceneTrialConfig, replay_scene_trial
    from viz.recordings.scene_trial import record_scene_trial

    for (scene, rho, combine, index), text in zip(
        scenes.telling_trials(study), config.scenes, strict=True
    ):
        trial = SceneTrialConfig(
            scene=text, combine=combine, rho=rho, alpha=config.alpha, index=index,
            trials=config.trials, interfaces=config.interfaces, seed=config.seed,
            n_cal=config.n_cal, marginals=config.marginals, dependence=config.dependence,
            temporal_phi=config.temporal_phi, planner=config.planner,
        )  # fmt: skip
        name = f"recordings/{scene.name}_trial{index:05d}.rrd"
        record_scene_trial(run.file(name), replay_scene_trial(trial))
        run.add(name)
