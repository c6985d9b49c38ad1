"""The pipeline study (`composim pipelines`): its conditions, rows, run directory, and
results that depend on no worker count or task split.

A few hundred trials of two scenes under a few variants: enough to check what the study
holds, not its numbers (the open loop's tests check those against closed forms).
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from sim.experiments.pipelines import study as ps
from sim.experiments.pipelines import variants as pv
from sim.model.scene_draws import SceneDraws
from sim.model.scenefile import load_scene, scene_description
from sim.parallel.pool import Inline

TRIALS = 100
INTERFACES = "independence,oracle,tracker"
VARIANTS = "injected,kalman,mismatched,difference+common,kalman+common"
OPENLOOP = "kalman,difference+common,kalman+common"
ARGS = {
    "scenes": "crossing,two-lanes",
    "pipelines": VARIANTS,
    "interface": INTERFACES,
    "trials": str(TRIALS),
    "openloop": OPENLOOP,
    "openloop_runs": "2000",
}


def config_of(**texts) -> ps.PipelinesConfig:
    from sim.options import read_all

    return ps.config_from(read_all(ps.OPTIONS, {**ARGS, **texts}))


@pytest.fixture(scope="module")
def split_study():
    """The study in this process, its trials split into tasks of 64 (2 per variant)."""
    patch = pytest.MonkeyPatch()
    patch.setattr(ps, "TASK_TRIALS", 64)
    try:
        study = ps.run_pipelines(config_of(), Inline().submit)
    finally:
        patch.undo()
    return study


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """`composim pipelines --out DIR` with two workers (one task per variant)."""
    from sim.cli import main

    out = tmp_path_factory.mktemp("pipelines") / "run"
    args = [f"--{k.replace('_', '-')}={v}" for k, v in ARGS.items()]
    status = main(["pipelines", *args, "--workers=2", "--format=json", f"--out={out}"])
    assert status == 0
    return out


def test_results_do_not_depend_on_workers_or_tasks(split_study, run_dir):
    document = json.loads((run_dir / "results.json").read_text())
    rows = json.loads(json.dumps(ps.study_rows(split_study)))
    assert document["rows"] == rows
    assert document["openloop"] == json.loads(json.dumps(ps.openloop_table(split_study)))
    assert pq.read_table(run_dir / "trials.parquet").equals(ps.trials_table(split_study))


def test_conditions_per_variant(split_study):
    """Tracker on Kalman pipelines only; one obstacle: product alone; several: product
    and union; a Kalman filter with a common error: not run, with the model's reason."""
    rows = ps.study_rows(split_study)
    for r in rows:
        if r["status"] != "ran":
            assert r["pipeline"] == "kalman+common" and "not implemented" in r["reason"]
            continue
        assert (r["interface"] == "tracker") <= (pv.estimator_of(r["pipeline"]) == "kalman")
        assert r["combine"] in (("product",) if r["obstacles"] == 1 else ("product", "union"))
        assert r["trials"] == TRIALS
    combos = {(r["scene"], r["pipeline"]) for r in rows}
    assert len(combos) == 2 * 5
    kalman = [r for r in rows if r["pipeline"] == "kalman" and r["scene"] == "two-lanes"]
    assert [(r["interface"], r["combine"]) for r in kalman] == [
        (n, c) for n in ("independence", "oracle", "tracker") for c in ("product", "union")
    ]


def test_paired_statistics_and_identities(split_study):
    """The matched filter's tracker is the oracle, trial by trial, and so is independence
    under injected independent errors; the excess over the oracle is the paired mean."""
    rows = ps.study_rows(split_study)
    by = {(r["scene"], r["pipeline"], r.get("interface"), r.get("combine")): r for r in rows}
    for scene in ("crossing", "two-lanes"):
        assert by[(scene, "kalman", "tracker", "product")]["identical_to_oracle"]
        assert by[(scene, "injected", "independence", "product")]["identical_to_oracle"]
        assert by[(scene, "kalman", "oracle", "product")]["excess_over_oracle_per_10k"] == 0.0
    for run in split_study.runs:
        if not run.ran:
            continue
        oracle = run.outcome("oracle", "product")
        for (c, combine), o in zip(run.conditions, run.outcomes, strict=True):
            row = by[(run.base.name, run.variant, c.interface, combine)]
            d = o.collided.astype(int) - run.outcome("oracle", combine).collided.astype(int)
            assert row["excess_over_oracle_per_10k"] == pytest.approx(1e4 * d.mean())
            if combine == "union":
                d = o.collided.astype(int) - run.outcome(c.interface, "product").collided
                assert row["excess_over_product_per_10k"] == pytest.approx(1e4 * d.mean())
        assert oracle is not None


def test_every_pipeline_of_a_scene_meets_the_same_worlds():
    config = config_of()
    for base in config.scene_models():
        draws = [
            SceneDraws(config.seed, 0, 300, scene)
            for _, _, scene, _ in ps.variant_runs(config)
            if scene is not None and scene.name.startswith(base.name + "-")
        ]
        for d in draws[1:]:
            assert np.array_equal(d.start_offset, draws[0].start_offset)
            assert np.array_equal(d.speed, draws[0].speed)


def test_variants_keep_the_lanes_and_replace_the_errors():
    """Every obstacle keeps its lane, start, speed and box; diagonal's across axis takes
    the along values times its across/along ratio (1/2)."""
    params = pv.PipelineParameters()
    diagonal = load_scene("diagonal")
    kalman = pv.variant_scene(diagonal, "mismatched", params).obstacles[0]
    o = diagonal.obstacles[0]
    assert (kalman.at, kalman.heading, kalman.start, kalman.speed, kalman.w) == (
        o.at, o.heading, o.start, o.speed, o.w,
    )  # fmt: skip
    assert kalman.pipeline == "kalman" and kalman.sigma_z == (0.5, 0.25)
    assert kalman.q == (0.3, 0.15) and kalman.q_true == (0.6, 0.3)
    difference = pv.variant_scene(load_scene("two-lanes"), "difference+common", params)
    assert difference.common.phi == 0.9 and difference.common.sigma == 0.2
    assert all(o.sigma_z == (0.25, 0.0) and o.window == 5 for o in difference.obstacles)
    injected = pv.variant_scene(load_scene("kalman-crossing"), "injected", params).obstacles[0]
    assert (injected.pipeline, injected.sigma_p, injected.q, injected.rho) == (
        "injected", (0.3, 0.0), (0.0, 0.0), None,
    )  # fmt: skip
    with pytest.raises(ValueError, match="not implemented"):
        pv.variant_scene(diagonal, "kalman+common", params)


def test_the_run_directory(run_dir, split_study):
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["command"] == "pipelines"
    for name in ("config.toml", "results.json", "pipelines.csv", "openloop.csv",
                 "pipelines.md", "trials.parquet"):  # fmt: skip
        assert name in manifest["files"], name
    md = (run_dir / "pipelines.md").read_text()
    # a claim only where the paired excess is resolved (> 2 SE on every scene), else a question
    assert md.startswith("# composim pipelines\n\n**A Kalman tracker's marginals do not") or (
        md.startswith("# composim pipelines\n\n**Do a Kalman tracker's marginals compose?**")
        and "not resolved above 2 standard errors" in md
    )
    assert "Not run: `kalman+common`" in md
    csv_lines = (run_dir / "pipelines.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + len(ps.study_rows(split_study))
    loop = (run_dir / "openloop.csv").read_text()
    assert "kalman+common,not run" in loop and "mirror_correlation" in loop
    figures = sorted(p.name for p in (run_dir / "figures").iterdir())
    assert figures == sorted(
        ["openloop_correlation.png", "openloop_coverage.png", "pipelines_collisions.png",
         "pipelines_excess.png"]
    )  # fmt: skip
    for png in (run_dir / "figures").iterdir():
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    recordings = sorted((run_dir / "recordings").iterdir())
    assert len(recordings) == 4  # one per variant that ran
    assert all(r.read_bytes()[:4] == b"RRF2" for r in recordings)
    assert any(r.name.startswith("two-lanes-difference-common_trial") for r in recordings)
    for r in split_study.runs:
        if r.ran:
            scene = load_scene(str(run_dir / "scenes" / f"{r.scene.name}.toml"))
            got, want = scene_description(scene), scene_description(r.scene)
            got.pop("source"), want.pop("source")
            assert got == want


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--pipelines=particle"], "--pipelines: 'particle' is not a pipeline variant"),
        (["--window=0"], "--window: 0 is outside the valid range"),
        (["--q=0"], "--q: 0 is outside the valid range"),
        (["--common-phi=1"], "--common-phi: 1 is outside the valid range"),
        (["--scenes=nowhere"], "scene 'nowhere' is neither a built-in scene nor"),
        (["--interface=oracle,oracle"], "listed more than once"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(cli_here, args, message):
    status, out, err = cli_here("pipelines", *args)
    assert status == 2 and out == ""
    assert err.startswith("composim: error: ") and message in err
    assert err.count("\n") == 1
