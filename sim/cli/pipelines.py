"""`composim pipelines`: the pipeline study, its tables, figures and recordings."""

from __future__ import annotations

import time

from sim import options as opt
from sim.cli.columns import maybe
from sim.cli.common import check_format, config_of, emit, log, open_run, progress
from sim.experiments.pipelines import study as ps
from sim.experiments.pipelines import variants as pv
from sim.io.formats import fixed, markdown_table, to_csv, to_json, to_table
from sim.parallel.pool import pool_for


def _ran(r: dict, render, key: str) -> str:
    return maybe(render, r[key]) if r["status"] == "ran" else ""


COLUMNS = [
    ("scene", lambda r: r["scene"]),
    ("pipeline", lambda r: r["pipeline"]),
    ("interface", lambda r: r.get("interface") or "not run"),
    ("combine", lambda r: r.get("combine") or ""),
    ("coll/10k", lambda r: _ran(r, fixed(1), "collisions_per_10k")),
    ("±se", lambda r: _ran(r, fixed(1), "collisions_per_10k_se")),
    ("vs oracle", lambda r: _ran(r, lambda x: f"{x:+.1f}", "excess_over_oracle_per_10k")),
    ("±se", lambda r: _ran(r, fixed(1), "excess_over_oracle_per_10k_se")),
    ("stop steps", lambda r: _ran(r, fixed(2), "mean_stop_steps")),
    ("timeouts", lambda r: _ran(r, str, "timeouts")),
    ("sigma_p", lambda r: _ran(r, fixed(3), "sigma_p")),
    ("sigma_v", lambda r: _ran(r, fixed(3), "sigma_v")),
    ("hidden rho", lambda r: _ran(r, lambda x: f"{x:+.3f}", "hidden_rho")),
]

OPENLOOP_COLUMNS = [
    ("pipeline", lambda r: r["pipeline"]),
    ("quantity", lambda r: r["quantity"]),
    ("interface", lambda r: r.get("interface") or ""),
    ("tau [s]", lambda r: "" if r.get("tau") is None else f"{r['tau']:g}"),
    ("lag", lambda r: "" if r.get("lag") is None else str(r["lag"])),
    ("measured", lambda r: maybe(fixed(4), r.get("measured"))),
    ("closed form", lambda r: maybe(fixed(4), r.get("closed_form"))),
    ("se", lambda r: maybe(fixed(4), r.get("se"))),
    ("z", lambda r: maybe(lambda x: f"{x:+.2f}", r.get("z"))),
]


def _by(rows: list[dict]) -> dict:
    return {
        (r["scene"], r["pipeline"], r["interface"], r["combine"]): r
        for r in rows
        if r["status"] == "ran"
    }


def _pair(a: dict, b: dict) -> str:
    """'A against B (+D ± se)': collisions per 10k of two matched conditions."""
    return (
        f"{a['collisions_per_10k']:.1f} against {b['collisions_per_10k']:.1f} per 10k "
        f"({a['excess_over_oracle_per_10k']:+.1f} ± {a['excess_over_oracle_per_10k_se']:.1f})"
    )


def _scenes_sentence(by, scenes, variant, first, combine, second="oracle") -> str:
    parts = []
    for scene in scenes:
        a, b = by.get((scene, variant, first, combine)), by.get((scene, variant, second, combine))
        if a is not None and b is not None:
            parts.append(f"{scene} {_pair(a, b)}")
    return "; ".join(parts)


def _resolved(by, scenes, variant, first, combine) -> bool | None:
    """Whether `first` collides more than the oracle by over 2 standard errors of the
    paired difference on every scene (None: not measured)."""
    excess = [
        (a["excess_over_oracle_per_10k"], a["excess_over_oracle_per_10k_se"])
        for scene in scenes
        if (a := by.get((scene, variant, first, combine))) is not None
    ]
    if not excess:
        return None
    return all(d > 2.0 * se for d, se in excess)


NOT_RESOLVED = " (not resolved above 2 standard errors on every scene at this many trials)"


def _reports(rows, variant) -> str:
    r = next((r for r in rows if r["pipeline"] == variant and r["status"] == "ran"), None)
    if r is None:
        return ""
    return (
        f"it reports sigma_p = {r['sigma_p']:.3f} m and sigma_v = {r['sigma_v']:.3f} m/s "
        f"and hides rho = {r['hidden_rho']:+.3f}"
    )


def headline(rows: list[dict], openloop: list[dict], config) -> list[str]:
    """The study's finding in numbers, one paragraph per point (Markdown)."""
    by = _by(rows)
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    c0 = config.combine[0]
    out = []
    p = config.parameters()
    kalman = _scenes_sentence(by, scenes, "kalman", "independence", c0)
    if kalman:
        resolved = _resolved(by, scenes, "kalman", "independence", c0)
        claim = (
            "A Kalman tracker's marginals do not compose."
            if resolved
            else ("Do a Kalman tracker's marginals compose?")
        )
        out.append(
            f"**{claim}** With a constant-velocity "
            f"filter whose model is the truth's (sigma_z = {p.kalman_sigma_z:g} m, q = "
            f"{p.q:g} m/s^2; {_reports(rows, 'kalman')}), the independence interface, which "
            f"is what a planner composes from the published marginals, collides against the "
            f"oracle (paired difference ± se): {kalman}{'' if resolved else NOT_RESOLVED}."
        )
    tracker = []
    for variant, word in (("kalman", "matched"), ("mismatched", "mismatched")):
        for scene in scenes:
            t, o = by.get((scene, variant, "tracker", c0)), by.get((scene, variant, "oracle", c0))
            if t is None or o is None:
                continue
            same = " (the same decisions on every trial)" if t["identical_to_oracle"] else ""
            tracker.append((word, scene, f"{_pair(t, o)}{same}"))
    if tracker:
        matched = "; ".join(f"{s} {text}" for w, s, text in tracker if w == "matched")
        mismatched = "; ".join(f"{s} {text}" for w, s, text in tracker if w == "mismatched")
        apart = _resolved(by, scenes, "mismatched", "tracker", c0)
        text = (
            "**The tracker interface (the filter's own P) is the oracle only when the filter "
            "is matched.**"
            if apart and all(t["identical_to_oracle"] for scene in scenes
                             if (t := by.get((scene, "kalman", "tracker", c0))) is not None)
            else "**The tracker interface (the filter's own P) against the oracle.**"
        )  # fmt: skip
        if matched:
            text += f" Matched, tracker against oracle: {matched}."
        if mismatched:
            text += (
                f" Mismatched (the truth accelerates with q_true = {p.q_ratio:g} q; "
                f"{_reports(rows, 'mismatched')}), tracker against oracle: {mismatched}."
            )
        out.append(text)
    difference = _scenes_sentence(by, scenes, "difference", "independence", c0)
    if difference:
        out.append(
            f"**A finite-difference velocity** (sigma_z = {p.difference_sigma_z:g} m, window "
            f"{p.window}; {_reports(rows, 'difference')}): independence against oracle: "
            f"{difference}."
        )
    baseline = _scenes_sentence(by, scenes, "injected", "independence", c0)
    if baseline:
        out.append(
            f"**The baseline**, injected independent errors (section 4's marginals, rho = 0), "
            f"where independence is the oracle: {baseline}."
        )
    common = _common_sentence(by, rows, scenes, config, openloop)
    if common:
        out.append(common)
    loop = _openloop_sentence(openloop, config)
    if loop:
        out.append(loop)
    not_run = {r["pipeline"]: r["reason"] for r in rows if r["status"] != "ran"}
    for reason in dict.fromkeys(not_run.values()):
        variants = ", ".join(f"`{v}`" for v, why in not_run.items() if why == reason)
        out.append(f"Not run: {variants}, on every scene: the model refuses them ({reason}).")
    return out


def _common_sentence(by, rows, scenes, config, openloop) -> str:
    """Product against union on the scenes of several obstacles, with and without the
    common error."""
    if len(config.combine) < 2:
        return ""
    c0, c1 = config.combine[:2]
    several = [s for s in scenes if any(r["scene"] == s and r["obstacles"] > 1 for r in rows)]
    parts = []
    for scene in several:
        for base in ("difference", "injected"):
            keys = [(scene, v, "oracle", c) for v in (base, base + pv.COMMON) for c in (c0, c1)]
            if not all(k in by for k in keys):
                continue
            without_0, without_1, with_0, with_1 = (by[k] for k in keys)
            parts.append(
                f"{scene} under `{base}`: the oracle with `{c0}` collides "
                f"{without_0['collisions_per_10k']:.1f} per 10k without the common error and "
                f"{with_0['collisions_per_10k']:.1f} with it; with `{c1}` "
                f"{without_1['collisions_per_10k']:.1f} and {with_1['collisions_per_10k']:.1f} "
                f"({c1} minus {c0} on the same trials: "
                f"{without_1[f'excess_over_{c0}_per_10k']:+.1f} ± "
                f"{without_1[f'excess_over_{c0}_per_10k_se']:.1f} without, "
                f"{with_1[f'excess_over_{c0}_per_10k']:+.1f} ± "
                f"{with_1[f'excess_over_{c0}_per_10k_se']:.1f} with), for "
                f"{with_1['mean_stop_steps'] - with_0['mean_stop_steps']:+.2f} stop steps"
            )
    if not parts:
        return ""
    moved = [
        by[(scene, v, "oracle", c1)]
        for scene in several
        for v in ("difference" + pv.COMMON, "injected" + pv.COMMON)
        if (scene, v, "oracle", c1) in by
    ]
    within = all(
        abs(r[f"excess_over_{c0}_per_10k"]) <= 2.0 * r[f"excess_over_{c0}_per_10k_se"]
        for r in moved
    )
    conclusion = (
        f"; so here the dependence across obstacles does not move `{c1}` against `{c0}` "
        "beyond twice its standard error"
        + (
            f" (where the combined risk is near alpha = {config.alpha:g}, union exceeds "
            f"product by q_1 q_2 <= alpha^2 / 4 = {config.alpha**2 / 4:.2g}: the two can "
            "only disagree by a second-order term)"
            if {c0, c1} == {"product", "union"}
            else ""
        )
        if within and moved
        else ""
    )
    mirror = [r for r in openloop if r["quantity"] == "mirror_correlation"]
    p = config.parameters()
    text = (
        f"**A common localisation error** (AR(1), phi = {p.common_phi:g}, sigma = "
        f"{p.common_sigma:g} m per route axis) enters every obstacle: "
    )
    if mirror:
        text += (
            "two obstacles on opposite lanes then have correlated position errors ("
            + ", ".join(
                f"{r['pipeline']} {r['measured']:+.3f}, closed form {r['closed_form']:+.3f}"
                for r in mirror
            )
            + " in the open loop), which `product` ignores and `union` bounds. "
        )
    return text + "; ".join(parts) + conclusion + "."


def _openloop_sentence(openloop: list[dict], config) -> str:
    rows = [r for r in openloop if r["quantity"] != "not run"]
    if not rows:
        return ""
    modules = [r for r in rows if r["quantity"] in ("position_coverage", "velocity_coverage")]
    corr = [r for r in rows if r["quantity"] == "correlation"]
    worst = max(rows, key=lambda r: abs(r["z"]))
    text = (
        f"**Open loop** ({config.openloop_runs} independent runs per pipeline, measured at step "
        f"{config.openloop_step}): every module covers "
        f"{min(r['measured'] for r in modules):.2%} to {max(r['measured'] for r in modules):.2%} "
        f"at nominal 95% (calibrated); the emergent correlations are "
        + ", ".join(
            f"{r['pipeline']} {r['measured']:+.3f} (closed form {r['closed_form']:+.3f})"
            for r in corr
        )
    )
    taus = [r for r in rows if r["quantity"] == "composed_coverage" and r["tau"] == 1.0]
    for name in ("independence", "tracker"):
        got = [r for r in taus if r["interface"] == name]
        if got:
            text += f"; {name}'s 95% interval of the position 1 s ahead covers " + ", ".join(
                f"{r['pipeline']} {r['measured']:.1%}" for r in got
            )
    return text + (
        f". Of its {len(rows)} numbers, the farthest from its closed form is "
        f"{worst['z']:+.2f} standard errors away ({worst['pipeline']}, {worst['quantity']})."
    )


def pipelines_table(study) -> str:
    """Markdown: each variant's obstacle-1 along-axis pipeline and its reports."""
    body = []
    for info in ps.variant_pipelines(study):
        if info["status"] != "ran":
            body.append([info["variant"], info["pipeline"], "not run", "", "", "", ""])
            continue
        params = ", ".join(
            f"{k} {info[k]:g}"
            for k in ("sigma_p", "sigma_v", "sigma_z", "window", "q", "q_true",
                      "common_sigma", "common_phi")
            if k in info
        )  # fmt: skip
        filt = (
            f"{info['filter_sigma_p']:.3f} / {info['filter_sigma_v']:.3f}"
            if "filter_sigma_p" in info
            else ""
        )
        body.append(
            [info["variant"], info["pipeline"], params, f"{info['reported_sigma_p']:.3f}",
             f"{info['reported_sigma_v']:.3f}", f"{info['hidden_rho']:+.3f}", filt]
        )  # fmt: skip
    return markdown_table(
        ["variant", "estimator", "parameters", "sigma_p [m]", "sigma_v [m/s]", "hidden rho",
         "filter's P: sigma_p / sigma_v"],
        "lllrrrr", body,
    )  # fmt: skip


def summary_markdown(study, document: dict, config, recordings: list[str]) -> str:
    rows, openloop = document["rows"], document["openloop"]
    p = config.parameters()
    text = "# composim pipelines\n\n" + "\n\n".join(headline(rows, openloop, config)) + "\n\n"
    text += (
        f"{config.trials} matched trials per condition (every pipeline of a scene meets the "
        f"same worlds), alpha = {config.alpha:g}, rho = 0 (pipelines make their own "
        f"dependence), interfaces {', '.join(config.interfaces)} (tracker: Kalman pipelines "
        f"only), combinations {', '.join(config.combine)} on scenes of several obstacles "
        f"(one obstacle: {config.combine[0]}, which every combination equals there). Excess "
        f"over the oracle: the paired difference of collisions per 10k on the same trials, "
        f"with its standard error.\n\n"
        f"## Pipelines\n\nParameters (chosen so that the reports are near section 4's "
        f"sigma_p = 0.30 m, sigma_v = 0.20 m/s; the across axis of a scene with across "
        f"errors, diagonal, takes the along values times the scene's own across/along "
        f"ratio): difference sigma_z = {p.difference_sigma_z:g} m, window {p.window}; "
        f"Kalman sigma_z = {p.kalman_sigma_z:g} m, q = {p.q:g} m/s^2 (the truth's too, "
        f"mismatched: q_true = {p.q_ratio:g} q); common error phi = {p.common_phi:g}, "
        f"sigma = {p.common_sigma:g} m. Obstacle 1's along-lane reports, stationary:\n\n"
        f"{pipelines_table(study)}\n"
    )
    text += f"## Closed loop\n\n```\n{to_table(rows, COLUMNS)}```\n\n"
    text += (
        f"## Open loop\n\nEach number against its closed form, with its Monte Carlo standard "
        f"error (from {config.openloop_runs} runs) and z = (measured - closed form) / se "
        f"(`openloop.csv`):\n\n```\n{to_table(openloop, OPENLOOP_COLUMNS)}```\n"
    )
    if recordings:
        text += "\n## Recordings\n\n" + "\n".join(f"- {r}" for r in recordings) + "\n"
    return text


def cmd_pipelines(args) -> int:
    check_format(args)
    config = config_of(args, ps.OPTIONS, ps.config_from)
    workers = opt.number("--workers", args.workers, lo=1, hi=64, kind=int)
    run = open_run(args, "pipelines", config.as_dict())
    t0 = time.perf_counter()
    planned = ps.variant_runs(config)
    total = config.trials * sum(scene is not None for _, _, scene, _ in planned)
    with pool_for(workers) as executor:
        study = ps.run_pipelines(config, executor.submit, progress("pipelines", total))
        elapsed = time.perf_counter() - t0
        emit_study(args, run, study, config, elapsed, workers)
    return 0


def emit_study(args, run, study, config, elapsed: float, workers: int) -> None:
    """The rows on stdout and, with --out, the run directory."""
    planned = len(study.runs)
    ran = sum(r.ran for r in study.runs)
    log(f"pipelines: {ran} scene variants ({planned - ran} not run) of {config.trials} "
        f"trials in {elapsed:.2f} s ({workers} workers)")  # fmt: skip
    rows = ps.study_rows(study)
    document = {
        "config": config.as_dict(),
        "rows": rows,
        "openloop": ps.openloop_table(study),
        "pipelines": ps.variant_pipelines(study),
    }
    emit(args, document, COLUMNS)
    if run is not None:
        t1 = time.perf_counter()
        write_study(run, study, config, document)
        run.timing("pipelines", elapsed)
        run.timing("outputs", time.perf_counter() - t1)
        run.finish()


def write_study(run, study, config, document: dict) -> None:
    """results.json, pipelines.csv, openloop.csv, pipelines.md, trials.parquet, each
    variant's scene file, the figures and the recordings."""
    from sim.model.scenefile import scene_toml
    from viz.figures.pipelines import render_pipeline_figures

    for r in study.runs:
        if r.ran:
            run.write_text(scene_file(r), scene_toml(r.scene))
    recordings = telling_trials(run, study, config)
    rows = document["rows"]
    run.write_text("results.json", to_json(document))
    run.write_text("pipelines.csv", to_csv(rows, lists="columns"))
    run.write_text("openloop.csv", to_csv(document["openloop"], lists="columns"))
    run.write_parquet("trials.parquet", ps.trials_table(study))
    for name, data in render_pipeline_figures(rows, document["openloop"]).items():
        run.write_bytes(f"figures/{name}", data)
    for name, _, trial in recordings:  # here: a worker forked from a process that has
        record_trial(trial, run.file(name))  # recorded before cannot (the Rerun SDK)
    lines = [f"`{name}`: {why}" for name, why, _ in recordings]
    run.write_text("pipelines.md", summary_markdown(study, document, config, lines))


def scene_file(r) -> str:
    """scenes/<scene>-<variant>.toml: the variant's scene, as a scene file."""
    return f"scenes/{r.scene.name}.toml"


def telling_trials(run, study, config) -> list[tuple[str, str, object]]:
    """(recordings/<scene>-<variant>_trial<index>.rrd, why, its `SceneTrialConfig`): per
    variant, its telling trial (`study.telling_trial`), to replay in the pymunk world under
    every interface it serves, from the variant's scene file."""
    from sim.experiments.scene_trial import SceneTrialConfig

    out = []
    for r in ps.recorded_runs(study):
        combine, index, why = ps.telling_trial(r)
        trial = SceneTrialConfig(
            scene=str(run.path / scene_file(r)), combine=combine, rho=ps.RHO,
            alpha=config.alpha, index=index, trials=config.trials,
            interfaces=tuple(n for n in config.interfaces if pv.serves(r.variant, n)),
            seed=config.seed, n_cal=config.n_cal,
        )  # fmt: skip
        out.append((f"recordings/{r.scene.name}_trial{index:05d}.rrd", f"{why}, under {combine}",
                    trial))  # fmt: skip
    return out


def record_trial(trial, path) -> None:
    """Replay one scene trial and write its recording to `path`."""
    from sim.experiments.scene_trial import replay_scene_trial
    from viz.recordings.scene_trial import record_scene_trial

    record_scene_trial(path, replay_scene_trial(trial))
