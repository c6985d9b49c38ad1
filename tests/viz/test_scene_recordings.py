"""Scene trial recordings: the entities of SPEC section 10, one region strip per step that
tests an obstacle, drawn from the step records, and the same data every time."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rerun as rr

from estimators.interfaces import PAPER_INTERFACES
from sim.experiments.scene_trial import SceneTrialConfig, replay_scene_trial
from viz.recordings.readback import BlueprintLayout, RecordingData, rule_matches
from viz.recordings.rerun_io import entity_name
from viz.recordings.scene_layout import to_view
from viz.recordings.scene_trial import ELLIPSE_POINTS, record_scene_trial, region_strips

INDEX = 61  # diagonal at rho = +0.9: independence hits obstacle 1, the others do not


@pytest.fixture(scope="module")
def replay():
    config = SceneTrialConfig(
        scene="diagonal", index=INDEX, rho=0.9, interfaces=(*PAPER_INTERFACES, "conformal")
    )
    return replay_scene_trial(config)


@pytest.fixture(scope="module")
def written(replay, tmp_path_factory):
    paths = []
    for k in (1, 2):
        path = tmp_path_factory.mktemp(f"scene{k}") / "scene.rrd"
        record_scene_trial(path, replay)
        paths.append(path)
    return paths


def _stream(path) -> dict[str, list]:
    """Every chunk of the recording store, read back with RrdReader, by entity."""
    out: dict[str, list] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def test_the_entities_exist(replay, written):
    entities = set(_stream(written[0]))
    n = replay.scene.n_obstacles
    want = {"/world/zone", "/world/lanes", "/world/route", "/risk/alpha", "/values", "/log"}
    for i in range(1, n + 1):
        want |= {f"/world/obstacles/{i}", f"/world/obstacles/{i}/estimate"}
    for name in replay.runs:
        e = entity_name(name)
        want |= {f"/world/{e}/robot", f"/risk/{e}", f"/decision/{e}", f"/outcome/{e}"}
        want |= {f"/world/{e}/prediction/{i}" for i in range(1, n + 1)}
        want |= {f"/risk/{e}/{i}" for i in range(1, n + 1)}
    assert want <= entities, sorted(want - entities)
    assert "/world/independence/collision" in entities
    assert "/world/oracle/collision" not in entities


def test_one_region_strip_per_step_that_tests_the_obstacle(replay, written):
    rec = RecordingData(written[0])
    for name, run in replay.runs.items():
        for i in range(replay.scene.n_obstacles):
            entity = f"/world/{entity_name(name)}/prediction/{i + 1}"
            _, strips = rec.column(entity, "LineStrips2D:strips")
            open_ = [s.obstacles[i] for s in run.steps if not s.obstacles[i].committed]
            counts = [len(row) for row in strips]
            assert counts == [0 if s.obstacles[i].committed else 1 for s in run.steps]
            drawn = np.array([row[0] for row in strips if len(row)])
            assert drawn.shape == (len(open_), ELLIPSE_POINTS + 1, 2)
            # drawn from the records, as region_strips makes them
            np.testing.assert_allclose(drawn, region_strips(replay, open_, i), atol=1e-5)
            means = np.array(
                [row[0] for row in rec.column(entity, "Points2D:positions")[1] if len(row)]
            )
            np.testing.assert_allclose(
                means, to_view(replay, [o.predicted for o in open_]), atol=1e-5
            )


def test_the_ellipse_holds_the_records_law(replay):
    """Rank 2, Gaussian: every point of the outline is at the 95% chi-square(2) radius."""
    run = replay.runs["oracle"]
    o = next(s.obstacles[0] for s in run.steps if not s.obstacles[0].committed)
    strip = region_strips(replay, [o], 0)[0]
    xx, xy, yy = o.cov
    inv = np.linalg.inv(np.array([[xx, xy], [xy, yy]]))
    d = strip - np.array(o.predicted)
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", d, inv, d), 5.991464547107979, rtol=1e-9)


def test_risks_end_at_commit_and_the_outcome_names_the_obstacle(replay, written):
    rec = RecordingData(written[0])
    for name, run in replay.runs.items():
        e = entity_name(name)
        steps, _ = rec.scalars(f"/risk/{e}/1")
        assert list(steps) == [s.step for s in run.steps if not s.obstacles[0].committed]
    outcome = json.loads(rec.properties["outcome"]["independence"])
    assert outcome["first_obstacle_hit"] == 1
    views = BlueprintLayout(written[0]).views
    assert any("independence hits 1" in str(v["name"]) for v in views.values())


def test_the_same_replay_gives_the_same_chunks_ids_and_order(written):
    def chunks(path):
        reader = rr.chunk.RrdReader(str(path))
        out = []
        for store in reader.recordings() + reader.blueprints():
            for chunk in reader.stream(store=store):
                out.append((store.kind, chunk.entity_path, chunk.id, chunk.to_record_batch()))
        return out

    first, second = chunks(written[0]), chunks(written[1])
    assert len(first) == len(second) > 20
    for (kind_a, entity_a, id_a, a), (kind_b, entity_b, id_b, b) in zip(first, second, strict=True):
        assert (kind_a, entity_a, id_a) == (kind_b, entity_b, id_b)
        assert a.equals(b), entity_a
        assert a.schema.metadata == b.schema.metadata, entity_a
    ra, rb = rr.chunk.RrdReader(str(written[0])), rr.chunk.RrdReader(str(written[1]))
    assert ra.recordings()[0].recording_id == rb.recordings()[0].recording_id
    assert ra.recordings()[0].application_id.startswith("composim_scene_trial-")


def test_every_risk_tab_shows_series(written):
    entities = RecordingData(written[0]).entities
    views = [v for v in BlueprintLayout(written[0]).views.values() if v["origin"] == "/risk"]
    assert [v["name"] for v in views] == ["all", "risk", "q1"]
    for view in views:
        for rule in view["queries"]:
            for line in rule.splitlines():
                assert any(rule_matches(line, "/risk", e) for e in entities), line
