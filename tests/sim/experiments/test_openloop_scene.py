"""`openloop --scene`: per obstacle and interface, the 2D region coverage beside the
along-lane numbers (SPEC section 10; estimators.plane)."""

from __future__ import annotations

import json
import math

import pytest

from estimators.plane import ellipse_quantile
from sim.experiments.openloop import (
    OPTIONS,
    OpenLoopConfig,
    SceneOpenLoopConfig,
    check_row,
    config_from,
    run_openloop,
)
from sim.options import read_all

N = 100_000
SCENE_KEYS = (
    "obstacle",
    "axis_rho",
    "region",
    "region_rank",
    "ellipse_coverage",
    "ellipse_analytic",
)
INTERFACES = ("independence", "empirical", "oracle", "robust", "budget:0.5", "conformal")

TILTED = """\
name = "tilted"
[robot]
start = [0.0, 0.0]
goal = [0.0, 6.0]
[[obstacle]]
at = 2.0
heading = 60.0
sigma_p = [0.30, 0.0]
sigma_v = [0.20, 0.0]
[[obstacle]]
at = 4.0
heading = -120.0
sigma_p = [0.25, 0.2]
sigma_v = [0.15, 0.25]
rho = [0.5, -0.3]
"""


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    path = tmp_path_factory.mktemp("scenes") / "tilted.toml"
    path.write_text(TILTED)
    return str(path)


def se(p: float, n: int = N) -> float:
    return math.sqrt(p * (1.0 - p) / n)


def scene_rows(scene: str, **kw) -> list[dict]:
    kw = {"samples": N, "rho": (-0.9, 0.0, 0.9), **kw}
    return run_openloop(SceneOpenLoopConfig(scene=scene, **kw))


def along(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in SCENE_KEYS}


def same(a: list[dict], b: list[dict]) -> bool:
    """Equal rows, bit for bit (a NaN equal to itself: the conformal interface's NLL)."""
    return json.dumps(a) == json.dumps(b)


@pytest.mark.parametrize("scene", ["diagonal", "crossing", "tilted"])
def test_oracle_ellipse_covers_nominal(scene, tilted):
    """The oracle's 95% ellipse of the composed 2D error covers 95% within 4 SE, with
    across-lane errors (diagonal, tilted's second obstacle) or without (rank 1)."""
    rows = scene_rows(tilted if scene == "tilted" else scene, interfaces=("oracle",))
    assert rows
    for row in rows:
        assert abs(row["ellipse_coverage"] - 0.95) <= 4 * se(0.95), row
        assert row["ellipse_analytic"] == pytest.approx(0.95, abs=1e-9)


@pytest.mark.parametrize("scene", ["diagonal", "two-lanes", "tilted"])
def test_every_interface_is_within_4_se_of_its_analytic_value(scene, tilted):
    rows = scene_rows(
        tilted if scene == "tilted" else scene, interfaces=INTERFACES, horizon=(1.0, 3.0)
    )
    assert {r["interface"] for r in rows} == set(INTERFACES)
    for row in rows:
        p = row["ellipse_analytic"]
        assert abs(row["ellipse_coverage"] - p) <= 4 * se(p) + 1e-12, row
        kind = "rectangle" if row["interface"] == "conformal" else "ellipse"
        assert row["region"] == kind


def test_crossing_along_numbers_equal_openloop_without_a_scene():
    """`--scene crossing`'s along-lane numbers are today's rows, bit for bit."""
    kw = dict(samples=20_000, rho=(-0.9, 0.3), interfaces=INTERFACES, horizon=(1.5, 3.0))
    plain = run_openloop(OpenLoopConfig(**kw))
    scene = run_openloop(SceneOpenLoopConfig(scene="crossing", **kw))
    assert {r["obstacle"] for r in scene} == {0}
    assert same([along(r) for r in scene], plain)


def test_adding_an_obstacle_moves_no_draw():
    """two-lanes' first obstacle has crossing's law: its rows are crossing's; the second
    obstacle's draws are its own."""
    kw = dict(samples=20_000, rho=(0.9,), interfaces=("empirical", "conformal"))
    crossing = scene_rows("crossing", **kw)
    two = scene_rows("two-lanes", **kw)
    assert same([r for r in two if r["obstacle"] == 0], crossing)
    second = [r for r in two if r["obstacle"] == 1]
    assert len(second) == 2
    assert not same([along(r) for r in second], [along(r) for r in crossing])


def test_exact_across_axis_uses_rank_one():
    """No across errors: the region is the 1-dof interval (95%), not a chi2(2) ellipse
    (98.56%); its analytic value is the interval's."""
    k2 = ellipse_quantile(2, 0.95)
    wrong = 2.0 * (0.5 * (1.0 + math.erf(math.sqrt(k2 / 2.0)))) - 1.0
    assert wrong == pytest.approx(0.98562, abs=1e-5)
    rows = scene_rows("crossing", interfaces=INTERFACES)
    for row in rows:
        assert row["region_rank"] == 1
        assert row["axis_rho"][1] is None
        assert row["ellipse_analytic"] == pytest.approx(row["analytic_coverage"]["0.95"], 1e-9)
        if row["interface"] == "oracle":
            assert abs(row["ellipse_coverage"] - 0.95) <= 4 * se(0.95)
            assert abs(row["ellipse_coverage"] - wrong) > 4 * se(wrong)


def test_diagonal_is_rank_two_and_a_file_rho_is_reported(tilted):
    assert {r["region_rank"] for r in scene_rows("diagonal", samples=1000)} == {2}
    rows = scene_rows(tilted, samples=1000, rho=(0.9,), interfaces=("oracle",))
    assert [r["axis_rho"] for r in rows] == [[0.9, None], [0.5, -0.3]]
    assert [r["region_rank"] for r in rows] == [1, 2]


def test_rows_pass_check_row_and_a_broken_one_does_not():
    config = SceneOpenLoopConfig(scene="diagonal", samples=1000, interfaces=INTERFACES)
    rows = run_openloop(config)
    assert all(check_row(config, r) is None for r in rows)
    broken = {k: v for k, v in rows[0].items() if k != "ellipse_coverage"}
    assert "ellipse_coverage" in check_row(config, broken)
    assert "not a column" in check_row(OpenLoopConfig(samples=1000), rows[0])


def test_config_without_a_scene_is_todays():
    values = read_all(OPTIONS, {})
    plain = config_from(values)
    assert type(plain) is OpenLoopConfig
    assert "scene" not in plain.as_dict() and "ellipse_level" not in plain.as_dict()
    scene = config_from({**values, "scene": "diagonal"})
    assert isinstance(scene, SceneOpenLoopConfig)
    assert scene.as_dict()["scene"]["name"] == "diagonal"
    with pytest.raises(ValueError, match="ellipse_level"):
        SceneOpenLoopConfig(scene="diagonal", ellipse_level=1.0)


def test_cli_table_and_json(cli):
    status, out, err = cli("openloop", "--scene", "two-lanes", "--samples", "2000")
    assert status == 0, err
    header = out.splitlines()[0]
    assert "obstacle" in header and "2D cov@0.95" in header and "2D analytic@0.95" in header
    status, out, err = cli(
        "openloop", "--scene", "diagonal", "--samples", "2000", "--format", "json"
    )
    assert status == 0, err
    document = json.loads(out)
    assert document["config"]["scene"]["name"] == "diagonal"
    assert all(set(SCENE_KEYS) <= set(r) for r in document["rows"])


def test_bad_input_is_one_line_exit_2(cli_many, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(TILTED.replace("heading = 60.0", "heading = 2.0"))
    runs = cli_many(
        [
            ("openloop", "--scene", "nosuch"),
            ("openloop", "--scene", str(bad)),
            ("openloop", "--scene", "crossing", "--sigma-p", "0.4"),
            ("openloop", "--scene", "crossing", "--radius", "0.6"),
            ("openloop", "--scene", "crossing", "--rrd", str(tmp_path / "x.rrd")),
        ]
    )
    for status, out, err in runs:
        assert status == 2, (out, err)
        assert len(err.strip().splitlines()) == 1, err
    assert "heading" in runs[1][2] and "--sigma-p" in runs[2][2] and "--rrd" in runs[4][2]
    assert not (tmp_path / "x.rrd").exists()
