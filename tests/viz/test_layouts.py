"""What the recordings show and how: hover values, layouts, filters, labels, colours.

Each recording is read back with `rerun.chunk.RrdReader` (viz.recordings.readback); the
stored blueprint is read back the same way, so every check is on the file itself.
"""

from __future__ import annotations

import colorsys
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from estimators.interfaces import PAPER_INTERFACES
from sim.experiments.closedloop import ClosedLoopConfig, closedloop_document, run_closedloop
from sim.experiments.openloop import OpenLoopConfig, run_openloop
from sim.experiments.trial import TrialConfig, replay_trial
from viz.recordings import marks, palette
from viz.recordings.batch import record_closedloop, record_openloop
from viz.recordings.batch_common import X_RANGE, row_entity, shown
from viz.recordings.readback import BlueprintLayout, RecordingData, rule_matches
from viz.recordings.rerun_io import entity_name
from viz.recordings.trial import record_trial, replay_outcomes
from viz.recordings.trial_scene import RISK_FLOOR, TrialScene
from viz.recordings.world_marks import q_text

RERUN = Path(sys.executable).parent / "rerun"
INDEX = 40  # at rho = +0.9 independence collides in this trial and the oracle does not
F32 = dict(rtol=0, atol=2e-5)  # positions are stored as float32


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    """(replay, recording) of trial 40 at rho +0.9 under the paper's interfaces."""
    replay = replay_trial(
        TrialConfig(index=INDEX, rho=0.9, interfaces=tuple(PAPER_INTERFACES), alpha=0.05)
    )
    path = tmp_path_factory.mktemp("trial") / "trial.rrd"
    record_trial(path, replay)
    return replay, path


@pytest.fixture(scope="module")
def batches(tmp_path_factory):
    """Small closed-loop (against rho), sensitivity (against alpha) and open-loop files."""
    out = tmp_path_factory.mktemp("batches")
    interfaces = ("independence", "oracle", "budget:0.5")
    files = {}
    for name, rho, alpha in (
        ("closedloop", (-0.9, 0.0, 0.9), (0.05,)),
        ("sensitivity", (-0.9, 0.9), (0.01, 0.05, 0.1)),
    ):
        config = ClosedLoopConfig(rho=rho, alpha=alpha, interfaces=interfaces, trials=300)
        rows = closedloop_document(config, run_closedloop(config))["rows"]
        record_closedloop(out / f"{name}.rrd", config, rows)
        files[name] = (out / f"{name}.rrd", rows)
    config = OpenLoopConfig(rho=(-0.9, 0.0, 0.9), interfaces=interfaces, samples=3000)
    rows = run_openloop(config)
    record_openloop(out / "openloop.rrd", config, rows)
    files["openloop"] = (out / "openloop.rrd", rows)
    return files


def _all_files(trial, batches):
    return {"trial": trial[1], **{k: v[0] for k, v in batches.items()}}


# ----------------------------------------------------------------------------- blueprints


@pytest.mark.parametrize("kind", ["trial", "closedloop", "sensitivity", "openloop"])
def test_every_blueprint_filter_matches_an_entity(trial, batches, kind):
    path = _all_files(trial, batches)[kind]
    entities = RecordingData(path).entities
    layout = BlueprintLayout(path)
    assert layout.views
    for view in layout.views.values():
        rules = view["queries"] or ["$origin/**"]
        for rule in rules:
            hits = [e for e in entities if rule_matches(rule, view["origin"], e)]
            assert hits, f"{kind}: the filter {rule!r} of view {view['name']!r} matches nothing"
        if view["class"] == "TimeSeries":  # standard errors are data, not lines
            shown = {
                e
                for e in entities
                for rule in rules
                if rule_matches(rule, view["origin"], e) and not rule.strip().startswith("-")
            }
            assert not [e for e in shown if e.endswith("/se")], view["name"]


def test_filters_are_exact_or_a_trailing_wildcard():
    assert rule_matches("+ $origin/**", "/vs_rho/alpha_0.05", "/vs_rho/alpha_0.05/a/se")
    assert rule_matches("+ $origin/oracle", "/x", "/x/oracle")
    assert not rule_matches("+ $origin/oracle", "/x", "/x/oracle/se")
    assert not rule_matches("- $origin/*/se", "/x", "/x/oracle/se")  # no inner wildcard
    assert rule_matches("/world/**", "/", "/world")


@pytest.mark.parametrize(
    ("kind", "opens_on"),
    [
        ("closedloop", "vs rho (alpha 0.05)"),
        ("sensitivity", "vs alpha (rho +0.9)"),  # the alpha study, not two-point lines
        ("openloop", "coverage (h = 3 s)"),
    ],
)
def test_batch_recordings_open_on_their_study(batches, kind, opens_on):
    layout = BlueprintLayout(batches[kind][0])
    assert layout.default_tab()["name"] == opens_on
    root = layout.containers[layout.root]
    assert len(root["contents"]) <= 5  # the tab bar does not overflow at 1600 px


def test_an_all_zero_statistic_gets_no_figure_but_keeps_its_series(batches):
    path, rows = batches["closedloop"]
    assert all(r["timeouts"] == 0 for r in rows)
    names = [v["name"] for v in BlueprintLayout(path).views.values()]
    assert not [n for n in names if "timeouts" in n]
    assert "/vs_rho/alpha_0.05/timeouts/oracle" in RecordingData(path).entities


def test_trial_layout_is_few_large_views(trial):
    replay, path = trial
    views = {v["name"]: v for v in BlueprintLayout(path).views.values()}
    world = next(v for n, v in views.items() if n.startswith("trial 40"))
    assert "independence collides at step" in world["name"]
    assert "stop steps 21 (independence) to 29" in world["name"]  # what differs
    assert sum(1 for v in views.values() if v["class"] == "2D") == 3  # world, errors, chart
    risk = next(v for n, v in views.items() if n.startswith("log10(q / alpha)"))
    lo, hi = risk["properties"]["ScalarAxis"]["ScalarAxis:range"][0]
    assert lo < RISK_FLOOR < 0.0 < np.log10(1.0 / replay.alpha) < hi
    assert risk["properties"]["PlotLegend"]["PlotLegend:visible"] == [False]  # no legend
    assert any(v["class"] == "TextDocument" and v["origin"] == "/key" for v in views.values())
    assert any(v["class"] == "TextDocument" and v["origin"] == "/values" for v in views.values())


def test_the_title_names_timeouts_and_collisions(tmp_path):
    names = ("independence", "empirical", "oracle", "robust", "conformal", "budget:0.5")
    config = TrialConfig(index=744, rho=-0.9, alpha=0.001, max_steps=45, interfaces=names)
    replay = replay_trial(config)
    path = tmp_path / "t.rrd"
    record_trial(path, replay)
    world = next(
        v["name"] for v in BlueprintLayout(path).views.values() if v["name"].startswith("trial")
    )
    assert "empirical, oracle collide at step 25" in world
    assert "5 interfaces time out" in world
    assert "stop steps 3 (conformal) to 38 (robust)" in world


# ----------------------------------------------------------------------------- hover values


def _values(rec: RecordingData, entity: str, component: str):
    steps, rows = rec.column(entity, component)
    return steps, [r[0] for r in rows]


def test_trial_hover_values_match_the_step_records(trial):
    replay, path = trial
    rec = RecordingData(path)
    for name, run in replay.runs.items():
        e, steps = entity_name(name), run.steps
        k = [s.step for s in steps]
        robot = f"/world/{e}/robot"
        t, x = _values(rec, robot, "x_m")
        assert t.tolist() == [*k, len(k)]
        np.testing.assert_array_equal(x, [s.robot_x for s in steps] + [steps[-1].robot_x_after])
        _, decision = _values(rec, robot, "decision")
        assert [d != "stop" for d in decision[:-1]] == [s.go for s in steps]
        assert [d == "committed" for d in decision[:-1]] == [s.committed for s in steps]
        assert decision[-1] == ("timed out" if run.outcome.timed_out[0] else "arrived")

        prediction = f"/world/{e}/prediction"
        t, centres = rec.points(prediction, "Boxes2D:centers")
        _, half = rec.points(prediction, "Boxes2D:half_sizes")
        assert t.tolist() == k
        lo, hi = run.column("decision_lo"), run.column("decision_hi")
        np.testing.assert_allclose(centres[:, 1] - half[:, 1], lo, **F32)
        np.testing.assert_allclose(centres[:, 1] + half[:, 1], hi, **F32)
        _, q = rec.column(f"{prediction}/q", "Points2D:labels")
        assert [str(v[0]) for v in q] == [q_text(s.risk) for s in steps]
        # a finished run's prediction is cleared (the obstacle moves on)
        cleared, _ = rec.column(prediction, "Clear:is_recursive")
        assert cleared.tolist() == [len(k)]

    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    _, y = _values(rec, "/world/obstacle", "y_m")
    np.testing.assert_array_equal(y[:-1], longest.column("obstacle_y"))
    for component, field in (
        ("y_hat_m", "y_hat"),
        ("v_hat_mps", "v_hat"),
        ("e_p_m", "e_p"),
        ("e_v_mps", "e_v"),
    ):
        _, values = _values(rec, "/world/obstacle/estimate", component)
        np.testing.assert_array_equal(values, longest.column(field))


def test_the_collision_step_is_marked_in_every_view(trial):
    replay, path = trial
    rec = RecordingData(path)
    outcomes = replay_outcomes(replay)
    colliders = [n for n, o in outcomes.items() if o["collided"]]
    assert colliders == ["independence"]
    first = outcomes["independence"]["first_collision_step"]
    assert rec.scalars("/risk/independence/collision")[0].tolist() == [first]
    assert rec.column("/world/independence/collision", "LineStrips2D:strips")[0].tolist() == [first]
    assert "/decisions/collisions" in rec.entities
    assert "/risk/oracle/collision" not in rec.entities
    # the contact shows where the boxes overlap: both boxes after the move, then it goes
    s = replay.runs["independence"].steps[first]
    half = 0.5 * replay.scenario.collision_half_width
    _, strips = rec.column("/world/independence/collision", "LineStrips2D:strips")
    ghosts = strips[0][:-2]  # the two boxes' dashes; then the cross's two strokes
    points = np.concatenate([np.asarray(strip).reshape(-1, 2) for strip in ghosts])
    assert points[:, 0].max() == pytest.approx(s.robot_x_after + half, abs=1e-5)
    assert points[:, 1].min() == pytest.approx(s.obstacle_y_after - half, abs=1e-5)
    assert abs(s.robot_x_after) <= 2 * half and abs(s.obstacle_y_after) <= 2 * half
    cleared, _ = rec.column("/world/independence/collision", "Clear:is_recursive")
    assert cleared.tolist() == [first + 1]
    # then the mark stays on the robot that collided, and only on it
    badge, _ = rec.column("/world/independence/robot/collided", "LineStrips2D:strips")
    assert badge.tolist() == list(range(first + 1, len(replay.runs["independence"].steps) + 1))
    assert not [e for e in rec.entities if e.startswith("/world/oracle/robot/collided")]


def test_risk_is_log_q_over_alpha_and_ends_at_commit(trial):
    replay, path = trial
    rec = RecordingData(path)
    for name, run in replay.runs.items():
        tested = [s for s in run.steps if not s.committed]
        t, values = rec.scalars(f"/risk/{entity_name(name)}")
        assert t.tolist() == [s.step for s in tested]
        expected = [max(np.log10(s.risk / replay.alpha), RISK_FLOOR) if s.risk else RISK_FLOOR
                    for s in tested]  # fmt: skip
        np.testing.assert_allclose(values, expected, rtol=1e-12)
        assert ((values > 0) == [not s.go for s in tested]).all()  # stop above the line


def test_a_bar_clear_of_the_zone_means_go(trial):
    replay, _ = trial
    r = replay.radius
    for run in replay.runs.values():
        for s in run.steps:
            if s.decision_lo > r or s.decision_hi < -r:
                assert s.risk < replay.alpha and s.go


def test_decision_lanes_follow_the_worlds_and_name_interfaces(tmp_path):
    names = ["robust", "budget:0.5", "independence"]
    replay = replay_trial(TrialConfig(index=INDEX, rho=0.9, interfaces=tuple(names)))
    path = tmp_path / "t.rrd"
    record_trial(path, replay)
    labels = [str(x) for x in RecordingData(path).static("/decisions/axis", "Points2D:labels")]
    labels = [label for label in labels if ": " in label]  # the lanes' titles
    assert [label.split(":")[0] for label in labels] == ["robust", "budget", "independence"]
    assert labels[1].startswith("budget:0.5: ")  # the registry name, not budget_0.5
    hover = RecordingData(path).static("/decisions/lanes", "interface")
    assert list(dict.fromkeys(str(n) for n in hover)) == names


def test_batch_figure_hover_values_match_the_rows(batches):
    path, rows = batches["closedloop"]
    rec = RecordingData(path)
    stat = "collisions_per_10k"
    mine = sorted((r for r in rows if r["interface"] == "oracle"), key=lambda r: r["rho"])
    base = f"/plots/vs_rho/alpha_0.05/{stat}/markers"
    markers = [e for e in rec.entities if e.startswith(base)]
    found = [m for m in markers if str(rec.static(m, "interface")[0]) == "oracle"]
    assert len(found) == 1
    np.testing.assert_array_equal(rec.static(found[0], "rho"), [r["rho"] for r in mine])
    np.testing.assert_array_equal(rec.static(found[0], stat), [r[stat] for r in mine])
    np.testing.assert_array_equal(rec.static(found[0], "se"), [r[f"{stat}_se"] for r in mine])


def test_rows_dataframe_holds_every_row(batches):
    path, rows = batches["closedloop"]
    rec = RecordingData(path)

    def column(quantity: str, name: str):
        entity = "/" + row_entity(quantity)
        (component,) = [c for c in rec.components(entity) if c.rstrip() == name]
        t, values = rec.column(entity, component, timeline="row")
        assert t.tolist() == list(range(len(rows)))
        return [v[0] for v in values]

    assert [str(n) for n in column("interface", "name")] == [r["interface"] for r in rows]
    assert column("rho", "value") == [r["rho"] for r in rows]
    assert column("stop steps", "mean") == [shown(r["mean_stop_steps"]) for r in rows]
    assert column("collisions", "count") == [r["collisions"] for r in rows]


def test_rows_show_quantities_in_order_and_few_digits(batches):
    for kind, first in (
        ("closedloop", ["interface", "rho", "alpha", "collisions"]),
        ("openloop", ["interface", "rho", "horizon [s]", "coverage"]),
    ):
        path, _ = batches[kind]
        (view,) = [v for v in BlueprintLayout(path).views.values() if v["name"] == "rows"]
        (order,) = view["properties"]["DataframeQuery"]["DataframeQuery:entity_order"]
        assert order[: len(first)] == ["/" + row_entity(q) for q in first]
        rec = RecordingData(path)
        assert set(order) == {e for e in rec.entities if e.startswith("/rows/")}
    assert shown(0.028409) == 0.028 and shown(153.3333) == 153.3 and shown(8.17284) == 8.173
    assert shown(3000) == 3000 and shown(0.0) == 0.0


def test_series_views_have_no_legend_and_round_x_labels(batches):
    for kind in ("closedloop", "openloop", "sensitivity"):
        path, _ = batches[kind]
        rec = RecordingData(path)
        series = [v for v in BlueprintLayout(path).views.values() if v["class"] == "TimeSeries"]
        assert series
        for view in series:
            assert view["properties"]["PlotLegend"]["PlotLegend:visible"] == [False]
            anchor = f"{view['origin']}/{X_RANGE}"
            assert f"+ $origin/{X_RANGE}" in view["queries"]
            timeline = next(t for t in ("rho_x100", "alpha_x100") if rec.scalars(anchor, t)[0].size)
            t, _ = rec.scalars(anchor, timeline)
            (r,) = view["properties"]["TimeAxis"]["TimeAxis:view_range"]
            # the first point of the view (the labels count from it) is its left edge
            assert t[0] == r["start"] and t[0] % 10 == 0
            entities = [e for e in rec.entities if e.startswith(view["origin"] + "/")]
            first = min(int(rec.scalars(e, timeline)[0].min()) for e in entities)
            assert first == t[0]  # the time cursor opens on the left edge, clear of the data


def test_closedloop_figures_show_what_differs(batches):
    path, rows = batches["closedloop"]
    rec = RecordingData(path)
    names = [v["name"] for v in BlueprintLayout(path).views.values() if v["class"] == "2D"]
    assert not [n for n in names if n.startswith("swept collisions")]
    assert not [n for n in names if n.startswith("mean completion time")]
    assert [n for n in names if n.startswith("collisions / the oracle's")]
    base = "/plots/vs_rho/alpha_0.05/swept_only_per_10k/markers"
    for m in [e for e in rec.entities if e.startswith(base)]:
        name = str(rec.static(m, "interface")[0])
        mine = sorted((r for r in rows if r["interface"] == name), key=lambda r: r["rho"])
        expected = [1e4 * (r["swept_collisions"] - r["collisions"]) / r["trials"] for r in mine]
        np.testing.assert_allclose(rec.static(m, "swept_only_per_10k"), expected)
    base = "/plots/vs_rho/alpha_0.05/collisions_vs_oracle/markers"
    oracle = {r["rho"]: r["collisions"] for r in rows if r["interface"] == "oracle"}
    for m in [e for e in rec.entities if e.startswith(base)]:
        name = str(rec.static(m, "interface")[0])
        assert name != "oracle"
        for rho, ratio in zip(
            rec.static(m, "rho"), rec.static(m, "collisions_vs_oracle"), strict=True
        ):
            (r,) = [r for r in rows if r["interface"] == name and r["rho"] == rho]
            assert ratio == pytest.approx(r["collisions"] / oracle[rho])
    key = str(rec.static("/key", "TextDocument:text")[0])
    assert "Mean completion time = 6 s + 0.2 s x mean stop steps" in key
    for r in rows:
        assert r["mean_completion_time_s"] == pytest.approx(6.0 + 0.2 * r["mean_stop_steps"])


# ----------------------------------------------------------------------------- labels, colours


def _label_boxes(anchors, labels, ppu: float) -> list[tuple[float, float, float, float]]:
    """Screen boxes (x0, y0, x1, y1) [px, y up] of labels as the viewer draws them."""
    boxes = []
    for (x, y), text in zip(anchors, labels, strict=True):
        width = len(str(text)) * marks.CHAR_PX + 2 * marks.PAD_PX
        top = y * ppu - marks.LABEL_DROP_PX + 4.0
        boxes.append((x * ppu - width / 2, top - marks.LINE_PX - 8.0, x * ppu + width / 2, top))
    return boxes


def _overlaps(boxes) -> list[tuple[int, int]]:
    out = []
    for i, a in enumerate(boxes):
        for j in range(i + 1, len(boxes)):
            b = boxes[j]
            if a[0] < b[2] - 1 and b[0] < a[2] - 1 and a[1] < b[3] - 1 and b[1] < a[3] - 1:
                out.append((i, j))
    return out


def _static_labels(rec: RecordingData, prefix: str):
    anchors, labels = [], []
    for entity in sorted(rec.entities):
        if entity.startswith(prefix) and rec.is_static(entity):
            found = rec.static(entity, "Points2D:labels")
            if found is not None:
                anchors += rec.static(entity, "Points2D:positions").tolist()
                labels += [str(x) for x in found]
    return anchors, labels


def test_static_labels_do_not_overlap_at_the_default_size(trial, batches):
    replay, path = trial
    rec = RecordingData(path)
    scene = TrialScene.of(replay)
    views = [
        (rec, "/world/", scene.world_ppu),
        (rec, "/errors/", scene.errors_ppu),
        (rec, "/decisions/", scene.chart_ppu),
    ]
    for kind in ("closedloop", "sensitivity", "openloop"):  # figures: one unit, one pixel
        batch = RecordingData(batches[kind][0])
        figures = {e.rsplit("/", 1)[0] for e in batch.entities if e.endswith("/axes")}
        views += [(batch, f"{figure}/", 1.0) for figure in sorted(figures)]
    for source, prefix, ppu in views:
        anchors, labels = _static_labels(source, prefix)
        assert len(labels) >= 5, prefix
        clashes = _overlaps(_label_boxes(anchors, labels, ppu))
        assert not clashes, (prefix, [(labels[i], labels[j]) for i, j in clashes])


def test_interface_colours_never_look_like_a_state_or_an_event():
    def hue(rgb):
        return colorsys.rgb_to_hsv(*(c / 255 for c in rgb[:3]))[0] * 360

    meanings = [palette.GO, palette.STOP, palette.COLLISION, palette.TIMED_OUT, palette.ESTIMATE]
    for name, color in palette.INTERFACE_COLORS.items():
        for other in meanings:
            d = abs(hue(color) - hue(other))
            assert min(d, 360 - d) >= 35, (name, color, other)
        assert max(color) - min(color) > 60, name  # not a grey (arrived, zone, truth)


def test_rrd_split_keeps_the_world_upright(trial, tmp_path):
    _, path = trial
    out = tmp_path / "split"
    out.mkdir()
    proc = subprocess.run(
        [str(RERUN), "rrd", "split", "-o", str(out), "--timeline", "step", "-n", "2", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    parts = sorted(out.iterdir())
    assert len(parts) == 2
    for part in parts:
        rec = RecordingData(part)
        for parent in ("/world", "/errors", "/decisions"):
            _, scales = rec.column(parent, "Transform3D:scale")
            assert scales and all(np.allclose(s, [[1, -1, 1]]) for s in scales), (part, parent)


def test_a_short_world_and_a_timeout_keep_their_layout(tmp_path):
    scenario = replace(TrialConfig().scenario, max_steps=12)
    replay = replay_trial(TrialConfig(index=3, interfaces=("oracle", "conformal")), scenario)
    path = tmp_path / "short.rrd"
    record_trial(path, replay)
    rec = RecordingData(path)
    assert replay.runs["oracle"].outcome.timed_out[0]
    _, decision = _values(rec, "/world/oracle/robot", "decision")
    assert decision[-1] == "timed out"
    assert BlueprintLayout(path).views
