"""`composim closedloop --scene` (SPEC section 10) in real processes: the scene `crossing`
gives `closedloop`'s output byte for byte, every built-in scene runs and reports its
obstacles, a run directory holds obstacles.csv, and bad input is one line and exit 2."""

from __future__ import annotations

import csv
import io
import json

import pytest

from sim.model.scenefile import BUILTIN_SCENES_DIR as ROOT_SCENES
from sim.model.scenefile import builtin_scene_names, load_scene

SMALL = ("--trials", "200", "--rho=-0.9,0,0.9", "--interface", "all")


CROSSING_CASES = {  # (options, formats compared)
    "all interfaces": (SMALL, ("csv", "json")),
    "laws, alphas, seed, steps": (
        ("--trials", "200", "--rho=0,0.9", "--marginals", "laplace", "--dependence", "clayton",
         "--temporal-phi", "0.5", "--interface", "all", "--alpha", "0.02,0.1", "--seed", "7",
         "--n-cal", "200", "--max-steps", "40"),
        ("csv",),
    ),
    "pymunk": (
        ("--trials", "6", "--rho=-0.9,0.9", "--interface", "oracle,conformal", "--engine",
         "pymunk"),
        ("csv",),
    ),
}  # fmt: skip


def test_scene_crossing_gives_closedloop_output_byte_for_byte(cli_many):
    """`--scene crossing` writes `closedloop`'s CSV byte for byte (several rho, every
    interface, other laws and thresholds, a step limit, the pymunk engine), and its JSON has
    the same rows and comparisons, with the scene's obstacle rows beside them."""
    cases = [(name, args, fmt) for name, (args, fmts) in CROSSING_CASES.items() for fmt in fmts]
    runs = []
    for _, args, fmt in cases:
        runs += [("closedloop", *args, "--format", fmt)]
        runs += [("closedloop", *args, "--scene", "crossing", "--format", fmt)]
    results = cli_many(runs, workers=2)
    for i, (case, _, fmt) in enumerate(cases):
        (s1, plain, e1), (s2, scene, e2) = results[2 * i], results[2 * i + 1]
        assert s1 == 0 and s2 == 0, (case, e1, e2)
        if fmt == "csv":
            assert plain == scene, case
            assert plain.count("\n") > 1
            continue
        a, b = json.loads(plain), json.loads(scene)
        assert a["rows"] == b["rows"] and a["comparisons"] == b["comparisons"], case
        assert "obstacles" not in a and len(b["obstacles"]) == len(b["rows"]), case
        for row, obstacles in zip(b["rows"], b["obstacles"], strict=True):
            assert obstacles["obstacle_collisions"] == [row["collisions"]], case


def test_every_builtin_scene_runs_and_reports_its_obstacles(cli_many):
    """Each built-in scene runs under --format json, with an "obstacles" list: one row per
    condition, per-obstacle counts as long as the scene's obstacles, first hits summing to
    the condition's collisions, per-obstacle collisions at least that sum's share."""
    names = builtin_scene_names()
    assert {"crossing", "two-lanes", "diagonal", "crosswalk", "intersection"} <= set(names)
    common = ("--trials", "200", "--rho=-0.9,0.9", "--interface", "oracle,robust")
    runs = [
        ("closedloop", "--scene", name, *common, "--combine", combine, "--format", "json")
        for name, combine in zip(names, ["product", "union", "max"] * len(names), strict=False)
    ]
    for name, (status, out, err) in zip(names, cli_many(runs, workers=2), strict=True):
        assert status == 0, (name, err)
        document = json.loads(out)
        n_obs = load_scene(name).n_obstacles
        rows, obstacles = document["rows"], document["obstacles"]
        assert isinstance(obstacles, list) and len(obstacles) == len(rows) == 4, name
        assert document["config"]["scene"]["name"] == name
        for row, o in zip(rows, obstacles, strict=True):
            assert (o["rho"], o["interface"], o["alpha"]) == (
                row["rho"], row["interface"], row["alpha"],
            )  # fmt: skip
            for key in ("obstacle_collisions", "obstacle_swept_collisions", "first_obstacle_hit"):
                assert len(o[key]) == n_obs, (name, key)
            assert sum(o["first_obstacle_hit"]) == row["collisions"], name
            assert sum(o["obstacle_collisions"]) >= row["collisions"], name
            assert max(o["obstacle_collisions"]) <= row["collisions"], name
            assert 0.0 <= o["mean_go_risk"] <= 1.0 and o["go_decisions"] > 0, name


UNKNOWN_KEY = """name = "typo"
[robot]
speed = 1.0
[[obstacle]]
at = 3.0
hedaing = 45.0
"""


@pytest.fixture
def typo_scene(tmp_path):
    path = tmp_path / "typo.toml"
    path.write_text(UNKNOWN_KEY, encoding="utf-8")
    return str(path)


BAD = {  # options -> words the error line must contain
    "unknown scene": (("--scene", "crosswalks"), ("crosswalks", "crosswalk")),  # close match
    "unknown key": (("--scene", "TYPO"), ("obstacle[1].hedaing", "heading")),
    "sigma-p": (("--scene", "two-lanes", "--sigma-p", "0.5"), ("--sigma-p", "sigma_p")),
    "combine": (("--scene", "two-lanes", "--combine", "bogus"), ("bogus", "--combine")),
    "combine alone": (("--combine", "bogus"), ("bogus",)),
}


def bad_args(case: str, typo_scene: str) -> tuple[str, ...]:
    args, _ = BAD[case]
    return ("closedloop", "--trials", "10", *(typo_scene if a == "TYPO" else a for a in args))


@pytest.mark.parametrize("case", list(BAD))
def test_bad_scene_input_is_one_line_and_exit_2(case, cli_here, typo_scene, assert_usage_error):
    """An unknown scene name, a scene file with an unknown key, --sigma-p beside --scene
    (the scene file sets it) and an unknown --combine: exit 2, one line naming the
    problem, no traceback, nothing on stdout."""
    status, out, err = cli_here(*bad_args(case, typo_scene))
    assert_usage_error(status, out, err)
    for word in BAD[case][1]:
        assert word in err, (case, err)


def test_bad_scene_input_in_a_real_process(cli_many, typo_scene, assert_usage_error):
    """Through `python -m sim.cli` (a sample of the cases): the same one line and exit 2."""
    sample = ["unknown key", "combine"]
    results = cli_many([bad_args(case, typo_scene) for case in sample], workers=2)
    for case, (status, out, err) in zip(sample, results, strict=True):
        assert_usage_error(status, out, err)
        for word in BAD[case][1]:
            assert word in err, (case, err)


def test_out_dir_holds_obstacles_csv(cli, tmp_path):
    """`--out DIR` with a scene writes obstacles.csv: one row per condition, a column per
    obstacle of each per-obstacle count, beside the run directory's usual files."""
    out = tmp_path / "run"
    status, _, err = cli(
        "closedloop", "--scene", "intersection", "--trials", "200", "--rho=0,0.9",
        "--interface", "independence,oracle", "--combine", "union", "--out", str(out),
    )  # fmt: skip
    assert status == 0, err
    for name in ("obstacles.csv", "trials.parquet", "summary.csv", "manifest.json"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader(io.StringIO((out / "obstacles.csv").read_text())))
    assert len(rows) == 4
    for row in rows:
        assert row["combine"] == "union"
        for i in range(4):
            for key in ("obstacle_collisions", "obstacle_swept_collisions", "first_obstacle_hit"):
                assert int(row[f"{key}_{i}"]) >= 0
        assert f"obstacle_collisions_{4}" not in row


def test_a_sweep_over_scenes_gives_closedloops_rows(cli_here, tmp_path):
    """A sweep's `scene` axis runs each scene as `closedloop --scene` does, its times at the
    scene's own step (a file with dt = 0.1 s beside a built-in)."""
    fine = tmp_path / "fine.toml"
    text = (ROOT_SCENES / "two-lanes.toml").read_text(encoding="utf-8")
    fine.write_text(text.replace('name = "two-lanes"', 'name = "fine"').replace(
        "\ndt = 0.2", "\ndt = 0.1"), encoding="utf-8")  # fmt: skip
    assert load_scene(str(fine)).robot.dt == 0.1
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(
        'experiment = "closedloop"\n[params]\ntrials = 150\nrho = 0.9\ninterface = "oracle"\n'
        f'[grid]\nscene = ["two-lanes", "{fine}"]\n',
        encoding="utf-8",
    )
    status, out, err = cli_here(
        "sweep", str(sweep), "--out", str(tmp_path / "s"), "--format", "csv"
    )
    assert status == 0, err
    swept = list(csv.DictReader(io.StringIO(out)))
    assert [r["scene"] for r in swept] == ["two-lanes", str(fine)]
    for row in swept:
        status, out, err = cli_here(
            "closedloop", "--scene", row["scene"], "--trials", "150", "--rho", "0.9",
            "--interface", "oracle", "--format", "csv",
        )  # fmt: skip
        assert status == 0, err
        (alone,) = csv.DictReader(io.StringIO(out))
        for key, value in alone.items():
            assert row[key] == value, (row["scene"], key)
