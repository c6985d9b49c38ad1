"""The command line against hostile surroundings: CSV logs beyond the readers' limits,
duplicate or mis-separated columns, closed or unwritable standard streams, huge values in
error lines, and paths that hold line breaks or escape sequences.

Every refusal is exit 2 and one bounded line `composim: error: ...`; a stream that is closed
gets nothing and never a traceback; every line composim prints for people stays one line
and reaches the terminal as text.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sim.cli import KEPT_CHARS, LINE_CHARS, VALUE_CHARS, _one_line
from sim.cli.paper import StageLog
from sim.errors import shown

ROOT = Path(__file__).resolve().parents[1]
BOUND = LINE_CHARS + 200  # the longest error line, its prefix and the cut's note included


def assert_one_line(status, out, err, *needles):
    """Exit 2, one bounded line `composim: error: ...` holding every needle, no stdout."""
    assert status == 2, err[-2000:]
    assert err.startswith("composim: error: "), err[:2000]
    assert err.count("\n") == 1 and err.endswith("\n"), err[:2000]
    assert "Traceback" not in err and "\x1b" not in err
    assert len(err) <= BOUND, len(err)
    assert out == ""
    for needle in needles:
        assert needle in err, err


def write_log(path: Path, header: str, n: int = 40, extra=None, sep=",") -> Path:
    """A CSV log: `header` and n rows of correlated errors e_p, e_v (then 1s, or `extra`)."""
    rng = np.random.default_rng(7)
    z = rng.standard_normal((n, 2))
    width = header.count(sep) + 1
    rows = []
    for i in range(n):
        cells = [f"{z[i, 0]:.6f}", f"{z[i, 0] / 2 + z[i, 1]:.6f}"] + ["1"] * (width - 2)
        if extra is not None:
            cells = extra(i, cells)
        rows.append(sep.join(cells))
    path.write_bytes(("\n".join([header, *rows]) + "\n").encode("utf-8"))
    return path


# ------------------------------------------------------------------ 9: CSV size limits


def test_a_csv_column_name_beyond_the_field_limit_is_one_line(tmp_path, cli_here):
    """A header name of more than 131,072 characters (Python's csv field limit)."""
    path = write_log(tmp_path / "log.csv", "e_p,e_v," + "x" * 140_000)
    assert_one_line(*cli_here("audit", path), "longer than 131072 characters")


def test_a_csv_header_line_beyond_1_mib_is_one_line(tmp_path, cli_here):
    """A header of 1.1 MiB (as many columns as fit): neither a cut header nor pyarrow's
    "cannot infer number of columns", but one line saying why."""
    names = ",".join(f"c{i}" for i in range(160_000))
    path = write_log(tmp_path / "log.csv", "e_p,e_v," + names, n=12)
    assert len(path.read_bytes().split(b"\n")[0]) > 1 << 20
    assert_one_line(*cli_here("audit", path), "header line", "longer than 1 MiB")


def test_a_csv_header_of_exactly_1_mib_is_read(tmp_path, cli_here):
    """The limit is pyarrow's CSV block: a header that fits, its terminator included, audits."""
    names = ["e_p", "e_v"]
    size = len("e_p,e_v\n")
    while size + len(f",c{len(names)}") <= 1 << 20:
        names.append(f"c{len(names)}")
        size += len(names[-1]) + 1
    names[-1] += "x" * ((1 << 20) - size)
    path = write_log(tmp_path / "log.csv", ",".join(names), n=12)
    assert len(path.read_bytes().split(b"\n")[0]) + 1 == 1 << 20
    status, _, err = cli_here("audit", path, "--bootstrap", "0")
    assert status == 0, err


def test_many_columns_audit_and_their_list_is_bounded(tmp_path, cli_here):
    """100,000 columns (a header under 1 MiB): the audit reads its two, and a missing
    column's message lists 40 of the others and counts the rest."""
    names = ",".join(f"c{i}" for i in range(100_000))
    path = write_log(tmp_path / "log.csv", "e_p,e_v," + names, n=12)
    status, out, err = cli_here("audit", path, "--bootstrap", "0", "--format", "json")
    assert status == 0, err
    assert json.loads(out)["input"]["rows"] == 12
    assert_one_line(
        *cli_here("audit", path, "--errors", "e_p,nope"), "column 'nope'", "(and 99962 more)"
    )


@pytest.mark.parametrize(
    "header", ['"e_p\nq",e_v,x', 'e_p,e_v,"x'], ids=["line-break-in-a-name", "open-quote"]
)
def test_a_csv_header_that_ends_inside_a_quote_is_one_line(header, tmp_path, cli_here):
    """Before: the name was cut at the line break ("column 'e_v' is not in") or pyarrow
    said "Empty CSV file or block"."""
    path = tmp_path / "log.csv"
    path.write_text(header + "\n" + "1,2,3\n" * 20)
    assert_one_line(*cli_here("audit", path), "ends inside a quoted column name")


def test_a_data_field_beyond_every_limit_audits_or_is_one_bounded_line(tmp_path, cli_here):
    """A 2 MB cell: in a column the audit does not read it audits; in one it reads, the
    line quotes its start and its length."""
    big = "y" * 2_000_000
    unused = write_log(
        tmp_path / "a.csv", "e_p,e_v,x", extra=lambda i, c: [*c[:2], big if i == 5 else "1"]
    )
    status, _, err = cli_here("audit", unused, "--bootstrap", "0")
    assert status == 0, err
    used = write_log(
        tmp_path / "b.csv", "e_p,e_v,x", extra=lambda i, c: [big if i == 5 else c[0], *c[1:]]
    )
    status, out, err = cli_here("audit", used)
    assert_one_line(status, out, err, "column 'e_p' is not numeric", "data row 6")
    assert "'" + "y" * KEPT_CHARS + "…' (2000000 characters)" in err


def test_nul_bytes_in_a_csv_are_refused_or_shown_escaped(tmp_path, cli_here):
    header = write_log(tmp_path / "h.csv", "e_p,e_v,g\x00")
    assert_one_line(*cli_here("audit", header), "binary content")
    number = write_log(
        tmp_path / "n.csv", "e_p,e_v", extra=lambda i, c: ["1\x002" if i == 3 else c[0], c[1]]
    )
    assert_one_line(*cli_here("audit", number), "data row 4 holds '1\\x002'")
    labels = ("c", "a\x00b")
    label = write_log(
        tmp_path / "g.csv", "e_p,e_v,g", n=60, extra=lambda i, c: [*c[:2], labels[i % 2]]
    )
    status, out, err = cli_here("audit", label, "--group-by", "g", "--bootstrap", "0")
    assert status == 0, err
    assert "a\\x00b" in out and "\x00" not in out


@pytest.mark.parametrize("column", [0, 2], ids=["error-column", "group-column"])
def test_bytes_that_are_not_utf8_far_into_a_csv_are_one_line(column, tmp_path, cli_here):
    """Past the first 8 KB (which the header's reading used to decode): before, pyarrow's
    "invalid UTF8 data" was an internal error."""
    path = write_log(tmp_path / "log.csv", "e_p,e_v,g", n=2000)
    lines = path.read_bytes().split(b"\n")
    cells = lines[1500].split(b",")
    cells[column] = b"\xe9" + cells[column]
    lines[1500] = b",".join(cells)
    path.write_bytes(b"\n".join(lines))
    status, out, err = cli_here("audit", path, "--group-by", "g", "--bootstrap", "0")
    assert_one_line(status, out, err, "is neither Parquet nor UTF-8 CSV")


# ------------------------------------------------------------------ 10: closed streams


def _shell(redirect: str, *args: str, cwd=None) -> subprocess.CompletedProcess:
    """`composim ARGS` in a process whose descriptors `redirect` closes or points elsewhere
    (`exec 1>&-`: Python then starts with sys.stdout None)."""
    command = f'exec {redirect}; exec "$@"'
    return subprocess.run(
        ["sh", "-c", command, "sh", sys.executable, "-m", "sim.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd or ROOT,
    )


def test_a_closed_stdout_is_refused_before_any_work(tmp_path):
    out = tmp_path / "run"
    proc = _shell("1>&-", "closedloop", "--trials", "100", "--out", str(out))
    assert_one_line(proc.returncode, "", proc.stderr, "standard output is closed")
    assert not out.exists()
    proc = _shell("1>&-", "--help")  # argparse prints the help there too
    assert_one_line(proc.returncode, "", proc.stderr, "standard output is closed")


def test_a_closed_stderr_prints_nothing_and_keeps_stdout_clean():
    """Before: the status line went to stdout (print(file=None)) or `isatty` failed."""
    proc = _shell("2>&-", "closedloop", "--trials", "100", "--format", "json")
    assert proc.returncode == 0
    assert json.loads(proc.stdout)["rows"]  # nothing but the results
    proc = _shell("2>&-", "closedloop", "--rho=x")
    assert (proc.returncode, proc.stdout) == (2, "")
    proc = _shell("1>&- 2>&-", "closedloop", "--trials", "100")
    assert (proc.returncode, proc.stdout, proc.stderr) == (2, "", "")


def test_commands_that_write_only_files_run_with_stdout_closed(tmp_path):
    proc = _shell("1>&-", "audit", "--example", str(tmp_path / "example.csv"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "example.csv").stat().st_size > 0
    assert proc.stderr.count("\n") == 2 and "Traceback" not in proc.stderr


def test_closed_descriptors_are_not_reused_by_files_composim_opens(tmp_path):
    """With 0, 1 and 2 closed, composim opens /dev/null on them: a file it opens later
    gets a descriptor of its own, not the one C libraries and workers write errors to."""
    report = tmp_path / "fds"
    code = (
        "import os, sys; from sim import cli; cli._wrap_streams(); "
        f"fd = os.open({str(tmp_path / 'f')!r}, os.O_CREAT | os.O_WRONLY); "
        f"open({str(report)!r}, 'w').write(str(fd) + ' ' + os.readlink('/proc/self/fd/2'))"
    )
    proc = subprocess.run(
        ["sh", "-c", 'exec 0<&- 1>&- 2>&-; exec "$@"', "sh", sys.executable, "-c", code],
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 0
    fd, target = report.read_text().split()
    assert int(fd) > 2 and target == os.devnull


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
def test_an_unwritable_stdout_or_stderr_is_one_line_or_nothing():
    """A full disk behind stdout: one line and exit 2 (before: a traceback, exit 1);
    behind stderr: the results are written, and bad input is exit 2 with nothing."""
    proc = _shell(">/dev/full", "closedloop", "--trials", "100")
    err = proc.stderr.splitlines()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert err[-1] == (
        "composim: error: cannot write the results to standard output (No space left on device)"
    )
    proc = _shell("2>/dev/full", "closedloop", "--trials", "100", "--format", "csv")
    assert proc.returncode == 0 and proc.stdout.startswith("rho,interface")
    proc = _shell("2>/dev/full", "closedloop", "--rho=x")
    assert (proc.returncode, proc.stdout) == (2, "")


# ------------------------------------------------------------------ 11: duplicate columns


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_a_duplicated_column_the_audit_reads_is_refused_by_name(suffix, tmp_path, cli_here):
    """Before: a CSV's first `e_p` was audited; a Parquet file gave pyarrow's "Multiple
    matches for FieldRef.Name(e_p)"."""
    rng = np.random.default_rng(3)
    columns = [pa.array(rng.standard_normal(40)) for _ in range(3)]
    table = pa.Table.from_arrays(columns, names=["e_p", "e_v", "e_p"])
    path = tmp_path / f"log{suffix}"
    if suffix == ".parquet":
        pq.write_table(table, path)
    else:
        write_log(path, "e_p,e_v,e_p")
    assert_one_line(
        *cli_here("audit", path), "--errors: column 'e_p' appears 2 times", "(columns 1, 3)"
    )


def test_a_duplicated_column_the_audit_does_not_read_is_no_matter(tmp_path, cli_here):
    path = write_log(tmp_path / "log.csv", "e_p,e_v,note,note")
    status, _, err = cli_here("audit", path, "--bootstrap", "0")
    assert status == 0, err


def test_csv_names_are_read_as_stripped_as_the_options_are(tmp_path, cli_here):
    """`e_p, e_v`: the header's names are stripped, and pyarrow reads under those names
    (before: "Column 'e_v' in include_columns does not exist in CSV file")."""
    spaced = write_log(tmp_path / "a.csv", "e_p, e_v , s")
    plain = write_log(tmp_path / "b.csv", "e_p,e_v,s")
    documents = []
    for path in (spaced, plain):
        status, out, err = cli_here("audit", path, "--bootstrap", "0", "--format", "json")
        assert status == 0, err
        documents.append({k: v for k, v in json.loads(out).items() if k not in ("input", "config")})
    assert documents[0] == documents[1]


# ------------------------------------------------------------------ 12: bounded lines


def test_a_long_option_value_is_cut_to_its_start_and_length(cli_here):
    status, out, err = cli_here("closedloop", "--rho=" + "a" * 102_400)
    assert_one_line(status, out, err, "--rho: '" + "a" * KEPT_CHARS + "…' (102400 characters)")
    assert len(err) < 400


def test_a_long_unquoted_word_is_cut(cli_here):
    """argparse quotes nothing: `unrecognized arguments: --interfaces=bbbb...`."""
    status, out, err = cli_here("closedloop", "--interfaces=" + "b" * 100_000)
    assert_one_line(status, out, err, "unrecognized arguments", "(100013 characters)")
    assert len(err) < 400


def test_a_huge_string_in_a_sweep_file_is_cut(tmp_path, cli_here):
    """A megabyte string (within a sweep file's size limit) in the error line: its start."""
    path = tmp_path / "s.toml"
    path.write_text('experiment = "' + "x" * 1_000_000 + '"\n')
    status, out, err = cli_here("sweep", path, "--out", tmp_path / "o")
    assert_one_line(status, out, err, "'" + "x" * KEPT_CHARS + "…' (1000000 characters)")
    assert len(err) < 600


def test_every_error_line_is_bounded():
    """The printer's contract on messages of every shape."""
    many = "available: " + ", ".join(f"'{'n' * 250}{i}'" for i in range(100))
    cases = {
        "quoted": "--x: '" + "a" * 10**6 + "' is not a number",
        "double-quoted": 'key "' + "b" * 10**5 + '" is unknown',
        "with spaces": "--x: '" + "a " * 10**5 + "' is bad",
        "controls": "--x: '" + "\x1b[2J\n" * 10**4 + "' is bad",
        "newlines": "--x: " + "\n" * 10**5 + "end",
        "many values": many,
        "apostrophes": "the audit's range and someone else's " + "c" * 5000,
    }
    for name, message in cases.items():
        line = _one_line(message)
        assert len(line) <= LINE_CHARS + 60, (name, len(line))
        assert shown(line) == line, name  # nothing left to escape: one line, as text
        for piece in line.split(" "):
            assert len(piece) <= max(VALUE_CHARS, KEPT_CHARS + 30) + 2, (name, piece[:80])
    assert _one_line(many).endswith(f"'{'n' * 250}99'")  # the end of a long line is kept
    short = "--rho: 'a\n\x1b[31mb' is not a number; valid: -1 <= rho <= 1"
    assert _one_line(short) == shown(short)  # short values are shown whole, escaped


# ------------------------------------------------------------------ 14: misleading lines


@pytest.mark.parametrize(("sep", "said"), [(";", "';'"), ("\t", "tabs")])
def test_a_log_separated_by_another_character_says_so(sep, said, tmp_path, cli_here):
    """Before: `column 'e_p' is not in 'log.csv'; available: t_s;e_p;e_v`. The audit has
    no separator option: the line says what the file seems to be."""
    path = write_log(tmp_path / "log.csv", sep.join(["t_s", "e_p", "e_v"]), sep=sep)
    assert_one_line(*cli_here("audit", path), f"seems to be separated by {said}, not commas")


HOSTILE = "q\x1b[2J\x1b]0;owned\x07\nsecond line\u202e"


def _assert_escaped_lines(text: str, count: int):
    assert text.count("\n") == count, text
    assert not any(c in text for c in "\x1b\x07\u202e"), text
    assert "\\x1b[2J" in text and "\\n" in text


def test_status_lines_escape_paths(tmp_path, cli_here):
    """`audit --example PATH` with a line break and escape sequences in PATH: two lines,
    each its own (before: four lines, and the sequences reached the terminal)."""
    path = tmp_path / f"{HOSTILE}.csv"
    status, out, err = cli_here("audit", "--example", path)
    assert status == 0, err
    _assert_escaped_lines(err, 2)
    status, out, err = cli_here("audit", path, "--bootstrap", "0")  # the table's first line
    assert status == 0, err
    assert out.splitlines()[0].startswith(f"composim audit: {shown(path)} (")
    _assert_escaped_lines(err + out.splitlines()[0] + "\n", 2)


def test_paper_stage_lines_escape_what_they_quote():
    stream = io.StringIO()
    log = StageLog(stream=stream)
    log.note(f"wrote 3 files to runs/{HOSTILE} in 1.0 s: manifest.json")
    log.done("figures", 1.0, f"{HOSTILE}.png")
    log.warn(HOSTILE)
    _assert_escaped_lines(stream.getvalue(), 3)


def test_sweep_status_lines_escape_paths(tmp_path, cli_here):
    sweep = tmp_path / "s.toml"
    sweep.write_text('experiment = "closedloop"\n[params]\ntrials = 64\n[grid]\nrho = [0.0]\n')
    status, _, err = cli_here("sweep", sweep, "--out", tmp_path / HOSTILE, "--no-trials")
    assert status == 0, err
    assert not any(c in err for c in "\x1b\x07\u202e"), err
    assert all(line.startswith("sweep: ") for line in err.splitlines()), err
    assert shown(tmp_path / HOSTILE) in err


def test_check_lines_escape_the_run_path(tmp_path, cli_here):
    run = tmp_path / HOSTILE
    shutil.copytree(ROOT / "runs" / "reference" / "quick", run)
    status, out, err = cli_here("check", run, "--reference", ROOT / "runs" / "reference" / "quick")
    assert status == 0, err
    _assert_escaped_lines(out, 1)
    assert "byte-identical" in out


def test_a_closed_pipe_on_stderr_drops_its_lines_and_the_run_goes_on(tmp_path):
    """`2>&1 | head -1`: once the reader is gone, stderr's lines are dropped and the
    command finishes its work (exit 0, a complete run directory), as documented."""
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "sweep"
    sweep = ["sweep", str(root / "runs" / "paper.toml"), "--out", str(out)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", *sweep],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(root)},
    )
    assert proc.stderr.readline()  # the first line, then the reader goes away
    proc.stderr.close()
    assert proc.wait(timeout=300) == 0
    assert json.loads((out / "manifest.json").read_text())["status"] == "complete"
