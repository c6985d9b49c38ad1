"""Rerun recordings: contents round-trip, stored blueprint, headless writing, atomic files."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimators.interfaces import PAPER_INTERFACES
from sim.experiments.trial import TrialConfig, replay_trial
from sim.model.scenario import PAPER_SCENARIO
from viz.recordings import trial as trial_recording
from viz.recordings.readback import RecordingData
from viz.recordings.rerun_io import entity_name, write_recording
from viz.recordings.trial import record_trial
from viz.recordings.trial_scene import RISK_FLOOR

RERUN = Path(sys.executable).parent / "rerun"
INDEX = 40  # at rho = +0.9 independence collides in this trial and the oracle does not
F32 = dict(rtol=0, atol=1e-5)  # positions are stored as float32


def trial_entities(names) -> set[str]:
    """Every entity of SPEC section 8 for a trial recording of these interfaces."""
    out = {
        "/world/zone",
        "/world/obstacle",
        "/world/obstacle/estimate",
        "/risk/alpha",
        "/errors/true_covariance",
        "/errors/sample",
    }
    for name in names:
        e = entity_name(name)
        out |= {
            f"/world/{e}/robot",
            f"/world/{e}/prediction",
            f"/risk/{e}",
            f"/decision/{e}",
        }
        if not name.startswith("conformal"):  # an empirical law composes no covariance
            out.add(f"/errors/{e}/covariance")
    return out


def replay(interfaces, index=INDEX, rho=0.9, scenario=PAPER_SCENARIO):
    return replay_trial(
        TrialConfig(index=index, rho=rho, interfaces=tuple(interfaces), alpha=0.05),
        scenario,
    )


def steps_of(rec: RecordingData, entity: str, component: str) -> np.ndarray:
    return rec.column(entity, component)[0]


# ----------------------------------------------------------------------------- trial


@pytest.fixture(scope="module")
def cli_trial(tmp_path_factory):
    """`composim trial --interface paper --format json --rrd` once: (document, recording)."""
    path = tmp_path_factory.mktemp("trial") / "trial.rrd"
    args = ["trial", "--rho", "0.9", "--interface", "paper", "--index", str(INDEX)]
    args += ["--format", "json", "--rrd", str(path)]
    proc = subprocess.run(
        [sys.executable, "-m", "sim.cli", *args], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), path


def test_trial_recording_round_trips_the_step_records(cli_trial):
    document, path = cli_trial
    rec = RecordingData(path)
    names = list(document["interfaces"])
    assert names == list(PAPER_INTERFACES)
    assert trial_entities(names) <= rec.entities
    assert rec.is_static("/world/zone") and rec.is_static("/errors/true_covariance")

    runs = document["interfaces"].values()
    longest = max(runs, key=lambda entry: len(entry["steps"]))["steps"]
    n = len(longest)
    for entity, component in [
        ("/world/obstacle/estimate", "Points2D:positions"),
        ("/risk/alpha", "Scalars:scalars"),
        ("/errors/sample", "Points2D:positions"),
    ]:
        assert steps_of(rec, entity, component).tolist() == list(range(n)), entity
    # the world has one more row, at step n: where the last move left it
    direct = replay(PAPER_INTERFACES)
    assert steps_of(rec, "/world/obstacle", "Boxes2D:centers").tolist() == list(range(n + 1))
    _, obstacle = rec.points("/world/obstacle", "Boxes2D:centers")
    last = max(direct.runs.values(), key=lambda run: len(run.steps)).steps[-1]
    ends = [s["obstacle_y"] for s in longest] + [last.obstacle_y_after]
    np.testing.assert_allclose(obstacle[:, 1], ends, **F32)
    np.testing.assert_array_equal(obstacle[:, 0], 0.0)
    _, estimate = rec.points("/world/obstacle/estimate")
    np.testing.assert_allclose(estimate[:, 1], [s["y_hat"] for s in longest], **F32)
    ns, _ = rec.column("/risk/alpha", "Scalars:scalars", timeline="sim_time")
    np.testing.assert_allclose(ns / 1e9, [s["t"] for s in longest], atol=1e-9)
    np.testing.assert_array_equal(rec.scalars("/risk/alpha")[1], 0.0)  # log10(q / alpha)

    for name, entry in document["interfaces"].items():
        e, steps = entity_name(name), entry["steps"]
        k = list(range(len(steps)))
        assert steps_of(rec, f"/world/{e}/robot", "Boxes2D:centers").tolist() == [*k, len(k)]
        for entity, component in [
            (f"/world/{e}/prediction", "Points2D:positions"),
            (f"/decision/{e}", "Scalars:scalars"),
            (f"/errors/{e}/covariance", "LineStrips2D:strips"),
        ]:
            assert steps_of(rec, entity, component).tolist() == k, (entity, component)
        # risk: on the steps that tested q (not once committed); Scalars are float64
        tested = [s for s in direct.runs[name].steps if not s.committed]
        assert steps_of(rec, f"/risk/{e}", "Scalars:scalars").tolist() == [s.step for s in tested]
        q = np.array([s.risk for s in tested])
        with np.errstate(divide="ignore"):
            expected = np.maximum(np.log10(q / 0.05), RISK_FLOOR)
        np.testing.assert_array_equal(rec.scalars(f"/risk/{e}")[1], expected)
        np.testing.assert_array_equal(rec.scalars(f"/decision/{e}")[1], [s["go"] for s in steps])
        _, robot = rec.points(f"/world/{e}/robot", "Boxes2D:centers")
        ends = [s["robot_x"] for s in steps] + [direct.runs[name].steps[-1].robot_x_after]
        np.testing.assert_allclose(robot[:, 0], ends, **F32)
        np.testing.assert_array_equal(robot[:, 1], 0.0)
        _, mean = rec.points(f"/world/{e}/prediction")
        np.testing.assert_allclose(mean[:, 1], [s["pred_mean"] for s in steps], **F32)
        _, half = rec.points(f"/world/{e}/prediction", "Boxes2D:half_sizes")
        z = 1.6448536269514722  # the rule's interval at alpha 0.05: the 5% and 95% quantiles
        np.testing.assert_allclose(half[:, 1], [z * s["pred_std"] for s in steps], rtol=1e-6)
        _, texts = rec.texts("/log")
        mine = [t for t in texts if t.startswith(f"{name}: ")]
        assert [("STOP" not in t) for t in mine] == [s["go"] for s in steps]
        _, outcome = rec.texts(f"/outcome/{e}")
        assert len(outcome) == 1 and ("COLLIDED" in outcome[0]) == entry["outcome"]["collided"]

    props = rec.properties
    trial = props["trial"]
    assert (trial["seed"], trial["index"], trial["rho"], trial["alpha"]) == (
        20260719,
        INDEX,
        0.9,
        0.05,
    )
    assert trial["interfaces"] == names
    for name, entry in document["interfaces"].items():
        assert json.loads(props["outcome"][entity_name(name)]) == entry["outcome"]
    # the story this trial tells
    assert document["interfaces"]["independence"]["outcome"]["collided"]
    assert not document["interfaces"]["oracle"]["outcome"]["collided"]


def test_covariance_ellipses_show_the_hidden_dependence(cli_trial):
    _, path = cli_trial
    rec = RecordingData(path)

    def on_ellipse(strip, rho):
        """x' C^-1 x along the strip, C the (e_p, e_v) covariance with correlation rho."""
        cpv = rho * 0.3 * 0.2
        inverse = np.linalg.inv([[0.09, cpv], [cpv, 0.04]])
        return np.einsum("ni,ij,nj->n", strip, inverse, strip)

    chi2_95 = -2.0 * np.log(0.05)  # the 95% region of a bivariate normal
    true_strip = rec.static("/errors/true_covariance", "LineStrips2D:strips")[0]
    _, independence = rec.column("/errors/independence/covariance", "LineStrips2D:strips")
    _, oracle = rec.column("/errors/oracle/covariance", "LineStrips2D:strips")
    np.testing.assert_allclose(on_ellipse(true_strip, 0.9), chi2_95, rtol=1e-5)  # tilted
    np.testing.assert_allclose(on_ellipse(independence[0][0], 0.0), chi2_95, rtol=1e-5)
    np.testing.assert_allclose(oracle[0][0], true_strip, atol=1e-6)
    # evenly spaced points (the closing one dropped) have the ellipse's correlation
    corr = np.corrcoef(true_strip[:-1].T)[0, 1]
    assert corr == pytest.approx(0.9, abs=1e-5)
    assert abs(np.corrcoef(independence[0][0][:-1].T)[0, 1]) < 1e-5  # axis-aligned


def test_interface_names_with_a_colon_and_a_non_gaussian_law(tmp_path):
    names = ["budget:0.5", "conformal"]
    r = replay(names, index=3)
    path = tmp_path / "t.rrd"
    record_trial(path, r)
    rec = RecordingData(path)
    assert trial_entities(names) <= rec.entities
    assert "/risk/budget_0.5" in rec.entities
    assert "/errors/conformal/covariance" not in rec.entities
    # its bar: the k-th smallest and largest predicted Y (k = ceil(alpha n)), as recorded
    run = r.runs["conformal"]
    _, centres = rec.points("/world/conformal/prediction", "Boxes2D:centers")
    _, half = rec.points("/world/conformal/prediction", "Boxes2D:half_sizes")
    np.testing.assert_allclose(centres[:, 1] - half[:, 1], run.column("decision_lo"), atol=1e-5)
    np.testing.assert_allclose(centres[:, 1] + half[:, 1], run.column("decision_hi"), atol=1e-5)
    for s in run.steps:  # a bar clear of the zone means q < alpha
        if s.decision_lo > r.radius or s.decision_hi < -r.radius:
            assert s.risk < r.alpha


def test_blueprint_is_stored_and_rerun_verifies_the_file(cli_trial):
    _, path = cli_trial
    rec = RecordingData(path)
    assert len(rec.recordings) == 1
    assert len(rec.blueprints) == 1
    proc = subprocess.run(
        [str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr


# ----------------------------------------------------------------------------- headless


def _status(key: str) -> int:
    text = Path("/proc/self/status").read_text()
    return int(re.search(rf"^{key}:\s+(\d+)", text, re.M).group(1))


def test_many_recordings_do_not_grow_threads_or_memory(tmp_path):
    from dataclasses import replace

    r = replay(["independence"], scenario=replace(PAPER_SCENARIO, max_steps=10))
    for i in range(10):  # warm up allocators and caches
        record_trial(tmp_path / f"r{i % 4}.rrd", r)
    threads, rss = _status("Threads"), _status("VmRSS")
    n = 60  # a leaked stream keeps 2 threads and about 1 MB: 120 threads, 60 MB
    for i in range(n):
        record_trial(tmp_path / f"r{i % 4}.rrd", r)
    assert _status("Threads") <= threads
    assert _status("VmRSS") - rss < n * 100  # [kB]: under 0.1 MB per recording
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r0.rrd", "r1.rrd", "r2.rrd", "r3.rrd"]
    assert trial_entities(["independence"]) <= RecordingData(tmp_path / "r3.rrd").entities


def _listening_sockets_of_this_process() -> list[str]:
    """LISTEN TCP sockets (IPv4 and IPv6) whose inode is an open fd of this process."""
    inodes = set()
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = str(fd.readlink())
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A" and fields[9] in inodes:  # 0A: TCP_LISTEN
                found.append(f"{table}: {fields[1]}")
    return found


def _children_of_this_process() -> list[str]:
    out = []
    for task in Path("/proc/self/task").iterdir():
        out += (task / "children").read_text().split()
    return out


def test_recordings_are_written_without_a_viewer_or_a_server(tmp_path, monkeypatch):
    # other tests in this process may have left workers or servers behind
    children, sockets = set(_children_of_this_process()), set(_listening_sockets_of_this_process())
    seen = []
    log_interface = trial_recording._log_interface

    def spy(stream, *args, **kwargs):
        new_sockets = set(_listening_sockets_of_this_process()) - sockets
        new_children = set(_children_of_this_process()) - children
        seen.append((sorted(new_sockets), sorted(new_children)))
        return log_interface(stream, *args, **kwargs)

    monkeypatch.setattr(trial_recording, "_log_interface", spy)
    record_trial(tmp_path / "t.rrd", replay(["independence", "oracle"]))
    assert seen == [([], []), ([], [])]  # while the stream is open: no server, no viewer
    assert set(_listening_sockets_of_this_process()) <= sockets
    assert set(_children_of_this_process()) <= children


# ----------------------------------------------------------------------------- files


def test_rrd_into_a_missing_directory_creates_it(cli, tmp_path):
    path = tmp_path / "a" / "b" / "trial.rrd"
    status, _, err = cli("trial", "--interface", "oracle", "--index", "1", "--rrd", str(path))
    assert status == 0, err
    assert trial_entities(["oracle"]) <= RecordingData(path).entities
    assert [p.name for p in path.parent.iterdir()] == ["trial.rrd"]  # no temporary left


def test_rrd_to_an_existing_file_needs_force(cli_here, tmp_path):
    path = tmp_path / "trial.rrd"
    path.write_bytes(b"precious")
    # --force replaces only a recording: a file of other bytes stays, even with --force,
    # and the message says so at once (it never sends the user to a --force that refuses)
    for force in ([], ["--force"]):
        status, out, err = cli_here("trial", "--interface", "oracle", "--rrd", str(path), *force)
        assert status == 2 and err.count("\n") == 1, err
        assert "not a file composim wrote" in err and "use --force" not in err, err
        assert out == ""
        assert path.read_bytes() == b"precious"
    path.unlink()
    status, _, err = cli_here("trial", "--interface", "independence", "--rrd", str(path))
    assert status == 0, err
    status, _, err = cli_here("trial", "--interface", "oracle", "--rrd", str(path))
    assert err.strip().splitlines() == [
        f"composim: error: recording '{path}' already exists (use --force to replace it)"
    ]
    status, _, err = cli_here("trial", "--interface", "oracle", "--rrd", str(path), "--force")
    assert status == 0, err
    assert "/risk/oracle" in RecordingData(path).entities


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_an_interrupted_write_never_leaves_a_complete_looking_file(tmp_path, monkeypatch, error):
    r = replay(["independence", "oracle"])
    calls = []

    def fail_midway(stream, *args, **kwargs):
        calls.append(1)
        if len(calls) == 2:  # after the first interface was logged
            raise error("interrupted")
        return log_interface(stream, *args, **kwargs)

    log_interface = trial_recording._log_interface
    monkeypatch.setattr(trial_recording, "_log_interface", fail_midway)
    fresh = tmp_path / "new" / "trial.rrd"
    with pytest.raises(error):
        record_trial(fresh, r)
    assert not fresh.parent.exists()  # nothing is created before the drawing is done
    old = tmp_path / "old.rrd"
    old.write_bytes(b"previous recording")
    calls.clear()
    with pytest.raises(error):
        record_trial(old, r)
    assert old.read_bytes() == b"previous recording"
    assert [p.name for p in tmp_path.iterdir()] == ["old.rrd"]  # no temporary left behind


def test_write_recording_replaces_only_on_success(tmp_path):
    path = tmp_path / "x.rrd"
    write_recording(path, "composim_test", lambda stream: stream.send_recording_name("first"))
    first = path.read_bytes()

    def fail(stream):
        stream.send_recording_name("second")
        raise ValueError("midway")

    with pytest.raises(ValueError):
        write_recording(path, "composim_test", fail)
    assert path.read_bytes() == first
    assert [p.name for p in tmp_path.iterdir()] == ["x.rrd"]


# ----------------------------------------------------------------------------- batches


def test_closedloop_recording_round_trips_the_rows(cli, tmp_path):
    path = tmp_path / "closedloop.rrd"
    status, out, err = cli(
        "closedloop",
        "--trials",
        "400",
        "--rho=-0.9,0,0.9",
        "--alpha",
        "0.01,0.05",
        "--interface",
        "independence,oracle,budget:0.5",
        "--format",
        "json",
        "--rrd",
        str(path),
    )
    assert status == 0, err
    rows = json.loads(out)["rows"]
    rec = RecordingData(path)
    assert rec.properties["timelines"]["rho_timeline"] == "rho_x100"
    assert rec.properties["timelines"]["alpha_timeline"] == "alpha_x100"
    assert len(rec.blueprints) == 1
    stats = [
        "collisions_per_10k",
        "swept_collisions_per_10k",
        "mean_stop_steps",
        "mean_completion_time_s",
        "timeouts",
    ]
    for alpha in (0.01, 0.05):
        for name in ("independence", "oracle", "budget:0.5"):
            mine = [r for r in rows if r["interface"] == name and r["alpha"] == alpha]
            ticks = [round(100 * r["rho"]) for r in mine]
            for stat in stats:
                entity = f"/vs_rho/alpha_{alpha:g}/{stat}/{entity_name(name)}"
                t, values = rec.scalars(entity, timeline="rho_x100")
                assert t.tolist() == ticks == [-90, 0, 90]
                np.testing.assert_array_equal(values, [r[stat] for r in mine])
                if stat != "timeouts":
                    _, se = rec.scalars(f"{entity}/se", timeline="rho_x100")
                    np.testing.assert_array_equal(se, [r[f"{stat}_se"] for r in mine])
    for rho in (-0.9, 0.0, 0.9):
        mine = [r for r in rows if r["interface"] == "oracle" and r["rho"] == rho]
        t, values = rec.scalars(f"/vs_alpha/rho_{rho:g}/mean_stop_steps/oracle", "alpha_x100")
        assert t.tolist() == [1, 5]
        np.testing.assert_array_equal(values, [r["mean_stop_steps"] for r in mine])
    assert "/plots/vs_rho/alpha_0.05/collisions_per_10k/error_bars" in rec.entities
    assert rec.is_static("/table")


def test_openloop_recording_round_trips_the_rows(cli, tmp_path):
    path = tmp_path / "openloop.rrd"
    status, out, err = cli(
        "openloop",
        "--samples",
        "4000",
        "--rho=-0.9,0,0.9",
        "--interface",
        "independence,oracle,conformal",
        "--format",
        "json",
        "--rrd",
        str(path),
    )
    assert status == 0, err
    rows = json.loads(out)["rows"]
    rec = RecordingData(path)
    levels = list(rows[0]["coverage"])
    for name in ("independence", "oracle", "conformal"):
        mine = [r for r in rows if r["interface"] == name]
        e = entity_name(name)
        for level in levels:
            t, values = rec.scalars(f"/h_3/coverage_{level}/{e}", "rho_x100")
            assert t.tolist() == [-90, 0, 90]
            np.testing.assert_array_equal(values, [r["coverage"][level] for r in mine])
            _, analytic = rec.scalars(f"/h_3/coverage_{level}/{e}/analytic", "rho_x100")
            np.testing.assert_array_equal(analytic, [r["analytic_coverage"][level] for r in mine])
        for stat in ("brier", "ece", "variance"):
            np.testing.assert_array_equal(
                rec.scalars(f"/h_3/{stat}/{e}", "rho_x100")[1], [r[stat] for r in mine]
            )
        nll = [r["nll"] for r in mine]
        if name == "conformal":  # an empirical law has no density: no NLL points
            assert nll == [None, None, None]  # NaN in the rows, null in JSON
            assert rec.scalars(f"/h_3/nll/{e}", "rho_x100")[1].size == 0
        else:
            np.testing.assert_array_equal(rec.scalars(f"/h_3/nll/{e}", "rho_x100")[1], nll)
    for part in ("position", "velocity"):
        _, values = rec.scalars(f"/h_3/component_coverage/{part}", "rho_x100")
        first = {r["rho"]: r for r in reversed(rows)}
        np.testing.assert_array_equal(
            values, [first[rho]["component_coverage"][part] for rho in (-0.9, 0.0, 0.9)]
        )
    assert "/plots/h_3/component_coverage/lines" in rec.entities


# ----------------------------------------------------------------------------- failures


def test_record_collisions_counts_trials_of_the_whole_batch(cli, tmp_path):
    """N is the number of recordings, whatever the grid: the batch's first N collided
    trials, in order of rho, alpha, trial."""
    out_dir = tmp_path / "run"
    status, _, err = cli(
        "closedloop",
        "--trials=300",
        "--rho=-0.9,0.9",
        "--alpha=0.05,0.1",
        "--interface=empirical",
        "--record-collisions=2",
        "--out",
        str(out_dir),
    )
    assert status == 0, err
    files = sorted(f.name for f in (out_dir / "recordings").iterdir())
    assert len(files) == 2
    assert all(f.startswith("collision_rho-0.9_alpha0.05_trial") for f in files)


def test_record_collisions_writes_listed_trial_recordings(cli, tmp_path):
    out_dir = tmp_path / "run"
    status, _, err = cli(
        "closedloop",
        "--trials",
        "3000",
        "--rho",
        "0.9",
        "--record-collisions",
        "3",
        "--out",
        str(out_dir),
    )
    assert status == 0, err
    files = sorted((out_dir / "recordings").iterdir())
    assert len(files) == 3
    assert all(
        re.fullmatch(r"collision_rho\+0\.9_alpha0\.05_trial\d{5}\.rrd", f.name) for f in files
    )
    summary = (out_dir / "summary.md").read_text()
    manifest = json.loads((out_dir / "manifest.json").read_text())
    assert manifest["status"] == "complete"
    for f in files:
        rel = f"recordings/{f.name}"
        assert f"`{rel}`" in summary
        assert rel in manifest["files"]
        rec = RecordingData(f)
        assert trial_entities(PAPER_INTERFACES) <= rec.entities
        assert rec.properties["trial"]["rho"] == 0.9
        assert len(rec.blueprints) == 1
        outcomes = [json.loads(v) for v in rec.properties["outcome"].values()]
        assert any(o["collided"] for o in outcomes)
        index = int(f.stem.rsplit("trial", 1)[1])
        assert f"trial {index}:" in summary
    # each equals a trial recording of the same index (the same replay)
    index = int(files[0].stem.rsplit("trial", 1)[1])
    direct = tmp_path / "direct.rrd"
    record_trial(direct, replay(PAPER_INTERFACES, index=index))
    a, b = RecordingData(files[0]), RecordingData(direct)
    assert a.entities == b.entities
    for name in PAPER_INTERFACES:
        np.testing.assert_array_equal(a.scalars(f"/risk/{name}")[1], b.scalars(f"/risk/{name}")[1])


def test_an_unwritable_place_is_a_usage_error(tmp_path):
    from sim.errors import UsageError

    (tmp_path / "file").write_text("not a directory")
    with pytest.raises(UsageError, match="cannot write recording"):
        write_recording(tmp_path / "file" / "x.rrd", "composim_test", lambda stream: None)
