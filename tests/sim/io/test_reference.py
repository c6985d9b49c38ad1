"""The checker of a paper run against the pinned reference: byte-identical, within
tolerance (with the largest difference and its place), or each number beyond it named."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from sim.io.reference import (
    ABSOLUTE_TOLERANCE,
    ENVIRONMENT,
    RELATIVE_TOLERANCE,
    RESULTS_FILES,
    compare_run,
    reference_for,
    relative_difference,
    write_reference,
)

REFERENCE = reference_for("quick")


@pytest.fixture
def run(tmp_path) -> Path:
    """A copy of the quick reference's results files, as a run directory holding them."""
    out = tmp_path / "run"
    for name in RESULTS_FILES:
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(REFERENCE / name, out / name)
    environment = json.loads((REFERENCE / ENVIRONMENT).read_text())
    (out / "manifest.json").write_text(json.dumps({"environment": environment}))
    return out


def edit_json(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc, indent=2) + "\n")


def test_the_reference_holds_every_results_file_and_its_environment():
    for protocol in ("quick", "paper"):
        ref = reference_for(protocol)
        for name in (*RESULTS_FILES, ENVIRONMENT):
            assert (ref / name).is_file(), (protocol, name)
        assert json.loads((ref / "results.json").read_text())["protocol"] == protocol
        assert json.loads((ref / ENVIRONMENT).read_text())["blas"], protocol


def test_an_identical_run_is_byte_identical(run):
    c = compare_run(run)
    assert c.identical and c.holds and not c.differences
    assert c.numbers > 10_000  # every number of every file was counted
    assert c.same_environment
    (line,) = c.summary()
    assert line.startswith("byte-identical to the reference") and line.endswith("(9 files)")


@pytest.mark.parametrize("factor", [1 + 3e-9, 1 - RELATIVE_TOLERANCE / 2])
def test_a_float_moved_within_tolerance_is_named_as_the_largest_difference(run, factor):
    def edit(doc):
        doc["extensions"]["dependence"][3]["ece"] *= factor

    edit_json(run / "results.json", edit)
    c = compare_run(run)
    assert not c.identical and c.holds
    assert [d.place for d in c.differences] == ["extensions.dependence[3].ece"]
    assert c.largest.relative == pytest.approx(abs(1 - factor), rel=1e-3)
    (line,) = c.summary()
    assert line.startswith("within tolerance") and "extensions.dependence[3].ece" in line
    # ... in the reference's own environment, where the bytes must agree: not ok
    assert c.same_environment and not c.ok and "not byte-identical" in line


def test_keys_in_another_order_are_named_and_every_value_still_compared(run):
    def edit(doc):
        row = doc["closedloop"]["rows"][0]
        moved = {k: row[k] for k in reversed(list(row))}
        moved["mean_stop_steps"] *= 1.5
        doc["closedloop"]["rows"][0] = moved

    edit_json(run / "results.json", edit)
    places = [d.place for d in compare_run(run).beyond_tolerance]
    assert "closedloop.rows[0] keys" in places
    assert "closedloop.rows[0].mean_stop_steps" in places


def test_a_csv_row_longer_than_its_header_is_named(run):
    path = run / "table1.csv"
    lines = path.read_text().splitlines()
    lines[1] += ",1.0"
    path.write_text("\n".join(lines) + "\n")
    assert [d.place for d in compare_run(run).beyond_tolerance] == ["table1.csv:2 cells"]


def test_a_difference_within_the_absolute_floor_is_reported_not_hidden(run):
    def edit(doc):
        doc["openloop"][0]["nll"] += ABSOLUTE_TOLERANCE / 4

    edit_json(run / "results.json", edit)
    c = compare_run(run)
    assert c.holds and [d.relative for d in c.differences] == [0.0]
    assert c.summary()[0].startswith("within tolerance")


def test_a_float_beyond_tolerance_is_named_with_both_values(run):
    path = run / "extensions" / "dependence.csv"
    lines = path.read_text().splitlines()
    header, row = lines[0].split(","), lines[1].split(",")
    k = header.index("brier")
    before = float(row[k])
    row[k] = repr(before * (1 + 10 * RELATIVE_TOLERANCE))
    lines[1] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    c = compare_run(run)
    assert not c.holds
    (d,) = c.beyond_tolerance
    assert d.place == "extensions/dependence.csv:2:brier"
    assert (d.run, d.reference) == (float(row[k]), before)
    summary = c.summary()
    assert summary[0].startswith("beyond tolerance") and len(summary) == 2
    assert repr(before) in summary[1] and row[k] in summary[1]


@pytest.mark.parametrize(
    "edit, place",
    [
        (
            lambda d: d["closedloop"]["rows"][0].update(collisions=3),
            "closedloop.rows[0].collisions",
        ),
        (
            lambda d: d["closedloop"]["rows"][0].update(interface="x"),
            "closedloop.rows[0].interface",
        ),
        (lambda d: d["calibration"].pop(), "calibration length"),
        (lambda d: d["config"].update(extra=1), "config keys"),
        (lambda d: d["closedloop"]["rows"][0].update(trials=3000.0), "closedloop.rows[0].trials"),
    ],
)
def test_integers_text_and_shapes_are_exact(run, edit, place):
    """A count moved by one, a text, a length, a key set, or an integer written as a float
    is beyond any tolerance."""
    edit_json(run / "results.json", edit)
    c = compare_run(run)
    assert not c.holds
    assert place in [d.place for d in c.beyond_tolerance]


def test_a_count_in_a_csv_is_exact(run):
    path = run / "table1.csv"
    lines = path.read_text().splitlines()
    k = lines[0].split(",").index("trials")
    row = lines[1].split(",")
    row[k] = str(int(row[k]) + 1)
    lines[1] = ",".join(row)
    path.write_text("\n".join(lines) + "\n")
    assert not compare_run(run).holds


def test_relative_difference_has_an_absolute_floor():
    assert relative_difference(0.0, ABSOLUTE_TOLERANCE / 2) == 0.0
    assert relative_difference(0.0, 1e-9) == 1.0
    assert relative_difference(1.0, 1.0 + 1e-8) == pytest.approx(1e-8, rel=1e-6)
    assert relative_difference(float("nan"), float("nan")) == 0.0
    assert relative_difference(1.0, float("inf")) == float("inf")


def test_another_environment_is_named(run):
    manifest = json.loads((run / "manifest.json").read_text())
    manifest["environment"]["blas"][0]["architecture"] = "Prescott"
    manifest["environment"]["packages"]["numpy"] = "9.9.9"
    (run / "manifest.json").write_text(json.dumps(manifest))
    edit_json(run / "results.json", lambda d: d["openloop"][0].update(nll=d["openloop"][0]["nll"]))
    c = compare_run(run)
    assert not c.same_environment
    assert c.ok  # equal values: nothing to say
    edit_json(
        run / "results.json",
        lambda d: d["openloop"][0].update(nll=d["openloop"][0]["nll"] * (1 + 1e-9)),
    )
    (line,) = compare_run(run).summary()
    assert "numpy " in line and "-> 9.9.9" in line and "Prescott" in line


def test_write_reference_copies_the_files_and_environment(run, tmp_path):
    ref = tmp_path / "ref"
    write_reference(run, ref)
    c = compare_run(run, ref)
    assert c.identical and c.same_environment


def test_cli_reports_each_promise_and_exits_by_it(run, cli_here):
    status, out, err = cli_here("check", run)
    assert status == 0 and "byte-identical" in out and not err
    edit_json(
        run / "results.json",
        lambda d: d["openloop"][0].update(nll=d["openloop"][0]["nll"] * (1 + 1e-9)),
    )
    status, out, err = cli_here("check", run)  # the reference's environment: bytes must agree
    assert status == 1 and "within tolerance" in out and "not byte-identical" in out
    manifest = json.loads((run / "manifest.json").read_text())
    manifest["environment"]["blas"][0]["architecture"] = "Prescott"
    (run / "manifest.json").write_text(json.dumps(manifest))
    status, out, err = cli_here("check", run)  # another environment: within tolerance holds
    assert status == 0 and "within tolerance" in out and "openloop[0].nll" in out
    assert "Prescott" in out
    edit_json(run / "results.json", lambda d: d["openloop"][0].update(nll=1.0))
    status, out, err = cli_here("check", run)
    assert status == 1 and "beyond tolerance" in out and "openloop[0].nll: run 1.0" in out


def test_cli_bad_input_is_one_line(run, tmp_path, cli_here):
    for args, words in [
        ((tmp_path / "nothing",), "not a paper run directory"),
        ((run, "--reference", tmp_path / "nothing"), "--reference"),
    ]:
        status, out, err = cli_here("check", *args)
        assert status == 2 and not out and err.count("\n") == 1 and words in err, err
    (run / "extensions" / "temporal.csv").unlink()
    status, out, err = cli_here("check", run)
    assert status == 2 and not out and err.count("\n") == 1 and "temporal.csv" in err, err
    assert "RUN" in err
    status, out, err = cli_here("check", REFERENCE, "--reference", run)
    assert status == 2 and "the reference" in err and "temporal.csv" in err, err
    (run / "results.json").write_text("{")
    status, out, err = cli_here("check", run)
    assert status == 2 and not out and err.count("\n") == 1, err
