"""Scene trial recordings with pipelines (SPEC section 11): detections, the published and
the true error laws, the Kalman filter's covariance over time and regime switches, read
back from the file and checked against the step records and the rule's own schedule;
the same data every time; section 10's scenes recorded as before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from estimators.plane import ellipse_quantile
from sim.engines.scene_run import SceneModel, scene_rule
from sim.experiments.scene_trial import SceneTrialConfig, replay_scene_trial
from sim.model.deployment import Condition
from viz.recordings import scene_pipelines
from viz.recordings.readback import BlueprintLayout, RecordingData, rule_matches
from viz.recordings.rerun_io import entity_name
from viz.recordings.scene_layout import SCENE_SHARES, SceneView, to_view
from viz.recordings.scene_pipelines import DETECTION_TRAIL
from viz.recordings.scene_trial import record_scene_trial
from viz.recordings.trial_scene import ELLIPSE_SCALE

# regimes-crossing trial 373: "clear" to step 11, "rain" (sigma_z doubles) from step 12;
# independence hits the obstacle at step 15, the oracle and the tracker do not
ROOT = Path(__file__).resolve().parents[2]
INDEX, SWITCH = 373, 12
INTERFACES = ("independence", "oracle", "tracker", "conformal")
F32 = dict(rtol=0, atol=2e-5)  # positions are stored as float32


@pytest.fixture(scope="module")
def replay():
    return replay_scene_trial(
        SceneTrialConfig(scene="regimes-crossing", index=INDEX, interfaces=INTERFACES)
    )


@pytest.fixture(scope="module")
def written(replay, tmp_path_factory):
    paths = []
    for k in (1, 2):
        path = tmp_path_factory.mktemp(f"pipeline{k}") / "trial.rrd"
        record_scene_trial(path, replay)
        paths.append(path)
    return paths


@pytest.fixture(scope="module")
def rec(written):
    return RecordingData(written[0])


def _longest(replay):
    return max(replay.runs.values(), key=lambda run: len(run.steps))


def _schedule(replay, name="tracker"):
    """The rule's own schedule of obstacle 1's along-lane axis (not the records')."""
    config = replay.config
    condition = Condition(config.rho, name, config.alpha)
    rule = scene_rule(condition, replay.scene, SceneModel.of(config.engine_model()))
    return rule.axes[0][0].schedule


def _quadratic_form(points, cov) -> np.ndarray:
    inv = np.linalg.inv(np.array([[cov[0], cov[1]], [cov[1], cov[2]]]))
    return np.einsum("ni,ij,nj->n", points, inv, points)


def test_the_pipeline_entities_exist(replay, rec):
    entities = rec.entities
    want = {
        "/world/obstacles/1/detections",
        "/world/obstacles/1/estimate/region",
        "/world/obstacles/1/regime",
        "/errors/true_covariance/1",
        "/errors/true_covariance/1/edge",
        "/errors/reported/1",
        "/errors/sample/1",
        "/errors/history/1",
        "/errors/axes/1",
        "/log/regime/1",
        f"/risk/regime/1/{SWITCH}",
        f"/covariance/regime/1/{SWITCH}",
    }
    want |= {
        f"/covariance/1/{who}/{q}"
        for who in ("true", "filter")
        for q in ("sigma_p", "sigma_v", "rho")
    }
    want |= {f"/errors/{entity_name(n)}/covariance/1" for n in INTERFACES if n != "conformal"}
    assert want <= entities, sorted(want - entities)
    assert "/errors/conformal/covariance/1" not in entities  # an empirical law: no covariance
    assert rec.is_static("/errors/axes/1")


def test_the_views_show_the_new_entities(written):
    """An error plane and a covariance plot, each filter matching something, and the
    regime line in the risk plots."""
    entities = RecordingData(written[0]).entities
    views = BlueprintLayout(written[0]).views
    names = [str(v["name"]) for v in views.values()]
    assert "errors 1 (e_p, e_v), 95%" in names
    assert any("sigma_p" in n for n in names)
    for view in views.values():
        for rule in view["queries"] or ["$origin/**"]:
            hits = [e for e in entities if rule_matches(rule, view["origin"], e)]
            assert hits, f"the filter {rule!r} of view {view['name']!r} matches nothing"
    plane = next(v for v in views.values() if v["name"] == "errors 1 (e_p, e_v), 95%")
    shown = {e for e in entities for r in plane["queries"] if rule_matches(r, "/", e)}
    assert {"/errors/true_covariance/1", "/errors/reported/1", "/errors/sample/1"} <= shown
    assert not [e for e in shown if e.startswith("/world")]
    risk = next(v for v in views.values() if v["name"] == "risk")
    assert any(rule_matches(r, "/risk", f"/risk/regime/1/{SWITCH}") for r in risk["queries"])


def test_the_records_carry_the_schedule_and_the_regimes(replay):
    schedule = _schedule(replay)
    for run in replay.runs.values():
        for s in run.steps:
            p = s.obstacles[0].pipeline
            assert p.pipeline == "kalman"
            assert p.regime == ("clear" if s.step < SWITCH else "rain")
            law = p.axes[0]
            assert p.axes[1] is None  # the across axis is exact
            np.testing.assert_allclose(law.true_cov, schedule.covariance[s.step].ravel()[[0, 1, 3]])
            assert law.sigma_p == schedule.sigma_p[s.step]
            assert law.sigma_v == schedule.sigma_v[s.step]
            np.testing.assert_allclose(
                law.filter_cov, schedule.filter_covariance[s.step].ravel()[[0, 1, 3]]
            )
    # matched filter: the tracker composes its P, which is the true law
    for s in replay.runs["tracker"].steps:
        law = s.obstacles[0].pipeline.axes[0]
        np.testing.assert_allclose(law.assumed_cov, law.filter_cov, rtol=1e-12)
        np.testing.assert_allclose(law.assumed_cov, law.true_cov, rtol=1e-9)
    for s in replay.runs["independence"].steps:
        law = s.obstacles[0].pipeline.axes[0]
        assert law.assumed_cov == pytest.approx((law.sigma_p**2, 0.0, law.sigma_v**2))
    assert all(np.isnan(s.obstacles[0].pipeline.axes[0].assumed_cov).all()
               for s in replay.runs["conformal"].steps)  # fmt: skip
    (switch,) = replay.switches
    assert (switch.step, switch.obstacle, switch.previous, switch.name) == (
        SWITCH,
        0,
        "clear",
        "rain",
    )
    assert switch.changes == ("sigma_z along 0.3 -> 0.6 m",)


def test_the_ellipses_are_the_laws(replay, rec):
    """Every outline point of the true and the reported ellipse is on the 95% contour of
    its step's covariance; the reported one is axis-aligned, the true one tilted."""
    laws = [s.obstacles[0].pipeline.axes[0] for s in _longest(replay).steps]
    steps, true = rec.column("/errors/true_covariance/1", "LineStrips2D:strips")
    assert list(steps) == list(range(len(laws)))
    _, reported = rec.column("/errors/reported/1", "LineStrips2D:strips")
    for law, t, r in zip(laws, true, reported, strict=True):
        assert len(t) == 1
        np.testing.assert_allclose(_quadratic_form(t[0], law.true_cov), ELLIPSE_SCALE**2, rtol=1e-4)
        dashes = np.concatenate(list(r))
        upright = (law.sigma_p**2, 0.0, law.sigma_v**2)
        # on the chords of the 64-gon outline: inside the contour by at most 1 - cos(pi / 64)
        q = _quadratic_form(dashes, upright) / ELLIPSE_SCALE**2
        assert np.all(q <= 1 + 1e-4) and np.all(q >= np.cos(np.pi / 64) ** 2 - 1e-4)
        assert law.rho > 0.6  # the Kalman filter's posterior correlation: tilted
    for name in ("independence", "oracle", "tracker"):
        run = replay.runs[name]
        steps, strips = rec.column(
            f"/errors/{entity_name(name)}/covariance/1", "LineStrips2D:strips"
        )
        assert list(steps) == [s.step for s in run.steps]
        for s, row in zip(run.steps, strips, strict=True):
            cov = s.obstacles[0].pipeline.axes[0].assumed_cov
            np.testing.assert_allclose(_quadratic_form(row[0], cov), ELLIPSE_SCALE**2, rtol=1e-4)


def test_the_samples_are_the_records_errors(replay, rec):
    longest = _longest(replay)
    steps, e = rec.points("/errors/sample/1")
    assert list(steps) == [s.step for s in longest.steps]
    np.testing.assert_allclose(e, [s.obstacles[0].errors[:2] for s in longest.steps], **F32)
    _, history = rec.column("/errors/history/1", "Points2D:positions")
    assert [len(h) for h in history] == [k + 1 for k in range(len(longest.steps))]


def test_the_detections_and_the_published_region(replay, rec):
    longest = _longest(replay)
    obs = [s.obstacles[0] for s in longest.steps]
    detections = to_view(replay, [o.pipeline.detection for o in obs])
    steps, crosses = rec.column("/world/obstacles/1/detections", "LineStrips2D:strips")
    assert list(steps) == list(range(len(obs)))
    for k, row in enumerate(crosses):
        shown = min(k + 1, DETECTION_TRAIL)
        assert len(row) == 2 * shown  # a cross of two strokes per detection
        centres = np.array([stroke.mean(axis=0) for stroke in row[::2]])
        np.testing.assert_allclose(centres, detections[k + 1 - shown : k + 1], **F32)
    # rank 1 (exact across axis): the segment estimate +- sqrt(chi2_1) sigma_p along the
    # lane, and a tick across each end
    _, regions = rec.column("/world/obstacles/1/estimate/region", "LineStrips2D:strips")
    half = np.sqrt(ellipse_quantile(1, 0.95))
    lane = to_view(replay, replay.lanes[0]) - to_view(replay, [0.0, 0.0])
    for o, row in zip(obs, regions, strict=True):
        assert len(row) == 3
        estimate = to_view(replay, o.estimate)
        ends = half * o.pipeline.axes[0].sigma_p * lane
        np.testing.assert_allclose(
            sorted(row[0][:, 1]), sorted([estimate[1] - ends[1], estimate[1] + ends[1]]), atol=2e-5
        )
        np.testing.assert_allclose(row[0][:, 0], estimate[0], atol=2e-5)


def test_the_filter_covariance_over_time_and_beside_it_the_true_one(replay, rec):
    schedule = _schedule(replay)
    n = len(_longest(replay).steps)
    p = schedule.filter_covariance[:n]
    c = schedule.covariance[:n]
    expected = {
        "filter/sigma_p": np.sqrt(p[:, 0, 0]),
        "filter/sigma_v": np.sqrt(p[:, 1, 1]),
        "filter/rho": p[:, 0, 1] / np.sqrt(p[:, 0, 0] * p[:, 1, 1]),
        "true/sigma_p": np.sqrt(c[:, 0, 0]),
        "true/sigma_v": np.sqrt(c[:, 1, 1]),
        "true/rho": c[:, 0, 1] / np.sqrt(c[:, 0, 0] * c[:, 1, 1]),
    }
    for key, values in expected.items():
        steps, got = rec.scalars(f"/covariance/1/{key}")
        assert list(steps) == list(range(n))
        np.testing.assert_allclose(got, values, rtol=1e-12)
    sp = expected["true/sigma_p"]
    assert sp[SWITCH - 1] == pytest.approx(sp[0])  # steady in "clear"
    assert sp[SWITCH] > sp[SWITCH - 1] * 1.1  # the reports grow after the switch


def test_the_regime_switch_is_marked_at_its_step(replay, rec):
    steps, texts = rec.texts("/log/regime/1")
    assert list(steps) == [SWITCH]
    assert "clear -> rain" in texts[0] and "sigma_z along 0.3 -> 0.6 m" in texts[0]
    for entity in (f"/risk/regime/1/{SWITCH}", f"/covariance/regime/1/{SWITCH}"):
        steps, values = rec.scalars(entity)
        assert list(steps) == [SWITCH, SWITCH]  # a vertical line
        assert values[0] < values[1]
    steps, names = rec.column("/world/obstacles/1/regime", "Points2D:labels")
    labels = [str(row[0]) for row in names]
    assert labels == ["clear" if k < SWITCH else "rain" for k in steps]
    _, tables = rec.column("/values", "TextDocument:text")
    assert "| clear |" in str(tables[SWITCH - 1][0]) and "| rain |" in str(tables[SWITCH][0])


def test_the_same_replay_gives_the_same_chunks(written):
    def chunks(path):
        reader = rr.chunk.RrdReader(str(path))
        out = []
        for store in reader.recordings() + reader.blueprints():
            for chunk in reader.stream(store=store):
                out.append((store.kind, chunk.entity_path, chunk.id, chunk.to_record_batch()))
        return out

    first, second = chunks(written[0]), chunks(written[1])
    assert len(first) == len(second) > 50
    for (kind_a, entity_a, id_a, a), (kind_b, entity_b, id_b, b) in zip(first, second, strict=True):
        assert (kind_a, entity_a, id_a) == (kind_b, entity_b, id_b)
        assert a.equals(b), entity_a


def test_an_across_axis_with_errors_has_a_plane_of_its_own(tmp_path):
    source = (ROOT / "runs/pipelines/kalman-crossing.toml").read_text()
    for old, new in (
        ('name = "kalman-crossing"', 'name = "kalman-across"'),
        ("sigma_z = [0.3, 0.0]", "sigma_z = [0.3, 0.2]"),
        ("q = [0.5, 0.0]", "q = [0.5, 0.3]"),
    ):
        assert old in source
        source = source.replace(old, new)
    scene = tmp_path / "kalman-across.toml"
    scene.write_text(source)
    replay = replay_scene_trial(
        SceneTrialConfig(scene=str(scene), index=3, interfaces=("independence", "tracker"))
    )
    assert [p.key for p in SceneView.of(replay).planes] == ["1", "1/across"]
    rank = {s.obstacles[0].pipeline.estimate_rank for s in replay.runs["tracker"].steps}
    assert rank == {2}
    path = tmp_path / "across.rrd"
    record_scene_trial(path, replay)
    entities = RecordingData(path).entities
    assert {"/errors/true_covariance/1/across", "/covariance/1/across/filter/rho"} <= entities
    views = {v["name"]: v for v in BlueprintLayout(path).views.values()}
    assert {"errors 1 (e_p, e_v), 95%", "errors 1 across (e_p, e_v), 95%"} <= set(views)
    assert "- /covariance/1/across/**" in views["1: sigma, rho"]["queries"]
    across = views["1 across: sigma, rho"]["queries"]
    assert any(rule_matches(r, "/covariance", "/covariance/1/across/true/rho") for r in across)


def test_section_10_scenes_record_as_before(monkeypatch, tmp_path):
    """No section 11 record, entity or view in a section 10 scene, and the pipeline marks
    are never drawn there."""
    replay = replay_scene_trial(
        SceneTrialConfig(scene="two-lanes", index=7, rho=0.9, interfaces=("independence", "oracle"))
    )
    assert not replay.pipelines and replay.switches == ()
    assert all(
        o.pipeline is None for run in replay.runs.values() for s in run.steps for o in s.obstacles
    )
    assert SceneView.of(replay).planes == ()

    def never(*args, **kwargs):
        raise AssertionError("a pipeline mark drawn in a section 10 scene")

    for name in (
        "log_pipeline_world",
        "log_error_plane",
        "log_covariance_series",
        "log_regime_switches",
    ):
        monkeypatch.setattr(scene_pipelines, name, never)
    path = tmp_path / "two-lanes.rrd"
    record_scene_trial(path, replay)
    entities = RecordingData(path).entities
    new = [
        e
        for e in entities
        if e.startswith(("/errors", "/covariance", "/log/regime", "/risk/regime"))
    ]
    new += [e for e in entities if e.endswith(("/detections", "/region", "/regime"))]
    assert not new
    views = BlueprintLayout(path).views
    assert [v["class"] for v in views.values()].count("2D") == 2  # the world and the chart
    assert SCENE_SHARES.keys == pytest.approx(1.0 - SCENE_SHARES.world)
