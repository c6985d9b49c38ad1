"""Result formats: tidy CSV (one value per cell) from rows whose JSON holds lists."""

from __future__ import annotations

import csv
import io
import json
import re

import pytest

from sim.io.formats import flatten, to_csv

ROW = {
    "rho": 0.5,
    "weights": [1.0, 3.0],
    "correlation": [[1.0, 0.4], [0.4, 1.0]],
    "coverage": {"0.95": 0.9, "ci": [0.88, 0.92]},
    "warnings": [],
    "interface": "oracle",
}
# a cell that holds several numbers: "0.5 0.8 0.9" or "[1.0, x] [x, 1.0]"
LIST_CELL = re.compile(r"^\[|^-?[0-9][0-9.e+-]*( -?[0-9][0-9.e+-]*)+$")


def test_a_list_becomes_one_column_per_element():
    assert flatten(ROW, lists="columns") == {
        "rho": 0.5,
        "weights_0": 1.0,
        "weights_1": 3.0,
        "correlation_0_0": 1.0,
        "correlation_0_1": 0.4,
        "correlation_1_0": 0.4,
        "correlation_1_1": 1.0,
        "coverage_0.95": 0.9,
        "coverage_ci_0": 0.88,
        "coverage_ci_1": 0.92,
        "warnings": None,
        "interface": "oracle",
    }


def test_joined_lists_keep_the_form_of_the_pinned_results_files():
    flat = flatten(ROW)
    assert flat["weights"] == "1.0 3.0" and flat["coverage_ci"] == "0.88 0.92"
    assert flat["correlation"] == "[1.0, 0.4] [0.4, 1.0]"


def test_unknown_list_form_is_refused():
    with pytest.raises(ValueError, match="lists"):
        flatten(ROW, lists="long")


def cells(text: str) -> list[dict]:
    return list(csv.DictReader(io.StringIO(text)))


def assert_tidy(text: str) -> None:
    rows = cells(text)
    assert rows
    for row in rows:
        for column, cell in row.items():
            assert not LIST_CELL.match(cell or ""), (column, cell)


def test_every_csv_a_command_writes_has_one_value_per_cell(tmp_path, cli_here):
    """audit (stdout and audit.csv), a sweep's results.csv with levels, run summaries;
    JSON keeps its lists."""
    log = tmp_path / "log.csv"
    assert cli_here("audit", "--example", log)[0] == 0
    status, out, err = cli_here("audit", log, "--bootstrap=20", "--format=csv")
    assert status == 0, err
    assert_tidy(out)
    assert "correlation_0_1" in cells(out)[0] and "weights_1" in cells(out)[0]
    status, out, err = cli_here("audit", log, "--bootstrap=20", "--out", tmp_path / "a")
    assert status == 0, err
    assert_tidy((tmp_path / "a" / "audit.csv").read_text())
    status, out, _ = cli_here("audit", log, "--bootstrap=20", "--format=json")
    assert json.loads(out)["rows"][0]["weights"] == [1.0, 3.0]

    sweep = tmp_path / "s.toml"
    sweep.write_text(
        'experiment = "openloop"\n[params]\nsamples = 100\nlevels = [0.5, 0.8, 0.95]\n'
        "[grid]\nrho = [0.0, 0.5]\n"
    )
    status, out, err = cli_here("sweep", sweep, "--out", tmp_path / "s", "--format=csv")
    assert status == 0, err
    for text in (out, (tmp_path / "s" / "results.csv").read_text()):
        assert_tidy(text)
        assert {"levels_0", "levels_1", "levels_2"} <= set(cells(text)[0])
    import pyarrow.parquet as pq

    assert "levels_2" in pq.read_table(tmp_path / "s" / "results.parquet").column_names

    status, _, err = cli_here("openloop", "--samples=100", "--out", tmp_path / "o")
    assert status == 0, err
    assert_tidy((tmp_path / "o" / "summary.csv").read_text())


def test_to_csv_of_rows_without_lists_is_unchanged():
    rows = [{"rho": 0.5, "coverage": {"0.95": 0.9}}, {"rho": 0.9, "coverage": {"0.95": 0.8}}]
    assert to_csv(rows, lists="columns") == to_csv(rows) == "rho,coverage_0.95\n0.5,0.9\n0.9,0.8\n"
