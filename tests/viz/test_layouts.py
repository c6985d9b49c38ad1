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
from viz.recordings.readback import BlueprintLayout, RecordingData, rule_matches
from viz.recordings.rerun_io import entity_name
from viz.recordings.trial import record_trial, replay_outcomes
from viz.recordings.trial_scene import INTERVAL_LEVEL, RISK_ZOOM, TrialScene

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
    world = next(v for n, v in views.items() if n.startswith("world"))
    assert "independence collides at step" in world["name"]
    assert sum(1 for v in views.values() if v["class"] == "2D") == 3  # world, errors, chart
    zoom = next(v for n, v in views.items() if n.startswith("risk q, zoomed"))
    lo, hi = zoom["properties"]["ScalarAxis"]["ScalarAxis:range"][0]
    assert (lo, hi) == (0.0, RISK_ZOOM * replay.alpha)  # alpha at a quarter of the height
    assert any(v["class"] == "TextDocument" and v["origin"] == "/key" for v in views.values())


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
        for component, field in (
            ("risk", "risk"),
            ("tau_s", "tau"),
            ("pred_mean_m", "pred_mean"),
            ("pred_std_m", "pred_std"),
        ):
            t, values = _values(rec, robot, component)
            assert t.tolist() == k
            np.testing.assert_array_equal(values, [getattr(s, field) for s in steps])
        _, decision = _values(rec, robot, "decision")
        assert [d.startswith("go") for d in decision[:-1]] == [s.go for s in steps]
        assert decision[-1] == ("timed out" if run.outcome.timed_out[0] else "arrived")

        prediction = f"/world/{e}/prediction"
        law = replay.interfaces[name].predict(
            run.column("y_hat"), run.column("v_hat"), run.column("tau")
        )
        lo, hi = law.central_interval(INTERVAL_LEVEL)
        for component, expected in (
            ("mean_m", run.column("pred_mean")),
            ("std_m", run.column("pred_std")),
            ("interval_lo_m", lo),
            ("interval_hi_m", hi),
            ("risk", run.column("risk")),
            ("tau_s", run.column("tau")),
        ):
            t, values = _values(rec, prediction, component)
            assert t.tolist() == k
            np.testing.assert_array_equal(values, np.asarray(expected, dtype=float))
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

    def column(entity: str, name: str):
        (component,) = [c for c in rec.components(entity) if c.rstrip() == name]
        t, values = rec.column(entity, component, timeline="row")
        assert t.tolist() == list(range(len(rows)))
        return [v[0] for v in values]

    assert [str(n) for n in column("/rows/condition", "interface name")] == [
        r["interface"] for r in rows
    ]
    assert column("/rows/condition", "rho (correlation)") == [r["rho"] for r in rows]
    assert column("/rows/result", "mean_stop_steps") == [
        float(f"{r['mean_stop_steps']:.6g}") for r in rows
    ]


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
