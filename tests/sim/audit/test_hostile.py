"""`composim audit` on hostile logs: extreme magnitudes, unusual Parquet types, pipes and
devices, labels holding control characters, and the options' messages.

Every refusal is exit 2 with one line `composim: error: ...` naming the column or option;
everything else audits.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
import stat
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from sim import audit
from sim.cli import main

N = 200


def assert_one_line(status, out, err, *needles):
    """Exit 2, one line `composim: error: ...` holding every needle, nothing on stdout."""
    assert status == 2, err
    assert err.startswith("composim: error: "), err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert out == ""
    for needle in needles:
        assert needle in err, err


def errors_table(n=N, scale=1.0, sigma_scale=None, seed=0, **extra) -> pa.Table:
    """Correlated errors e_p, e_v (rho = 0.45) times `scale`, with sigma columns."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, 2))
    s = scale if sigma_scale is None else sigma_scale
    columns = {
        "e_p": scale * z[:, 0],
        "e_v": scale * (0.5 * z[:, 0] + z[:, 1]),
        "sigma_p": np.full(n, s),
        "sigma_v": np.full(n, 1.1 * s),
    }
    columns.update(extra)
    return pa.table(columns)


def write(table: pa.Table, path: Path) -> Path:
    if path.suffix == ".parquet":
        pq.write_table(table, path)
    else:
        pacsv.write_csv(table, path)
    return path


def audit_json(cli_here, path, *options):
    status, out, err = cli_here("audit", path, "--format=json", *options)
    assert status == 0, err
    return json.loads(out)


# ----------------------------------------------------------------------------- item 5


@pytest.mark.parametrize("scale", [1e300, 1e154, 1e35])
@pytest.mark.parametrize("sigmas", [None, "sigma_p,sigma_v"])
def test_huge_errors_are_refused_naming_the_column_and_range(scale, sigmas, tmp_path, cli_here):
    """Errors beyond 1e30 are refused (they once gave rho = nan and 100% coverage)."""
    path = write(errors_table(scale=scale, sigma_scale=1.0), tmp_path / "big.csv")
    extra = ["--sigmas", sigmas] if sigmas else []
    status, out, err = cli_here("audit", path, "--bootstrap=20", *extra)
    assert_one_line(status, out, err, "column 'e_p'", "1e-30", "1e+30")


@pytest.mark.parametrize("scale", [1e-300, 1e-160, 1e-35])
@pytest.mark.parametrize("sigmas", [None, "sigma_p,sigma_v"])
def test_tiny_errors_are_refused_naming_the_column_and_range(scale, sigmas, tmp_path, cli_here):
    """Errors below 1e-30 are refused (they once raised ZeroDivisionError)."""
    path = write(errors_table(scale=scale, sigma_scale=1.0), tmp_path / "tiny.csv")
    extra = ["--sigmas", sigmas] if sigmas else []
    status, out, err = cli_here("audit", path, "--bootstrap=20", *extra)
    assert_one_line(status, out, err, "'e_p'", "1e-30", "1e+30")


@pytest.mark.parametrize("sigma", [1e-300, 1e300])
def test_extreme_sigma_columns_are_refused(sigma, tmp_path, cli_here):
    path = write(errors_table(sigma_scale=sigma), tmp_path / "s.csv")
    status, out, err = cli_here("audit", path, "--sigmas", "sigma_p,sigma_v")
    assert_one_line(status, out, err, "--sigmas", "column 'sigma_p'", "1e-30", "1e+30")


@pytest.mark.parametrize(
    "option",
    [
        ["--sigmas", "1e300,fit"],
        ["--sigmas", "fit,1e-300"],
        ["--weights", "1,1e40"],
        ["--weights", "1e-40,1"],
        ["--horizon", "1e-40"],
        ["--horizon", "3,1e31"],
    ],
)
def test_extreme_declared_sigmas_weights_and_horizons_are_refused(option, tmp_path, cli_here):
    path = write(errors_table(), tmp_path / "l.csv")
    status, out, err = cli_here("audit", path, *option)
    assert_one_line(status, out, err, option[0], "1e-30", "1e+30")


def test_sentinel_rows_beyond_the_range_are_invalid_values(tmp_path, cli_here):
    """A few rows holding a sentinel (3.4e38, FLT_MAX) are counted, and dropped on request."""
    table = errors_table()
    e_p = table.column("e_p").to_numpy().copy()
    e_p[[3, 50, 77]] = 3.4e38
    path = write(table.set_column(0, "e_p", pa.array(e_p)), tmp_path / "sentinel.csv")
    status, out, err = cli_here("audit", path, "--bootstrap=20")
    assert_one_line(status, out, err, "3 of 200 rows", "e_p: 3 beyond 1e+30", "--drop-missing")
    document = audit_json(cli_here, path, "--bootstrap=20", "--drop-missing")
    assert document["rows"][0]["n"] == 197


def test_a_group_of_tiny_errors_is_not_audited_and_says_why(tmp_path, cli_here):
    """The pooled log is in range, one group is not: that group is skipped with a warning."""
    table = errors_table(g=np.array(["ok", "tiny"] * (N // 2)))
    tiny = np.arange(N) % 2 == 1
    e = {c: table.column(c).to_numpy().copy() for c in ("e_p", "e_v")}
    for c in e:
        e[c][tiny] *= 1e-300
    table = table.set_column(0, "e_p", pa.array(e["e_p"])).set_column(1, "e_v", pa.array(e["e_v"]))
    path = write(table, tmp_path / "g.csv")
    document = audit_json(cli_here, path, "--group-by", "g", "--bootstrap=20")
    assert [r["group"] for r in document["rows"]] == [None, "ok"]
    assert any("g = tiny" in w and "1e-30" in w for w in document["warnings"])


FIELDS = ("rho", "rho_ci", "p_value_independence", "variance_ratio", "coverage", "coverage_ci")


@pytest.mark.parametrize("sigmas", [None, "sigma_p,sigma_v"])
def test_audits_inside_the_range_are_scale_invariant(sigmas, tmp_path, cli_here):
    """The same log in units 1e-25 or 1e25 times larger gives the same dependence and
    coverage (to rounding), and sigmas and biases in its own units."""
    extra = ["--bootstrap=50", *(["--sigmas", sigmas] if sigmas else [])]
    rows = {}
    for scale in (1e-25, 1.0, 1e25):
        path = write(errors_table(scale=scale), tmp_path / f"s{scale:g}.csv")
        rows[scale] = audit_json(cli_here, path, *extra)["rows"][0]
    for scale in (1e-25, 1e25):
        for key in FIELDS:
            assert_close(rows[scale][key], rows[1.0][key], key)
        m, m1 = rows[scale]["marginal"]["e_p"], rows[1.0]["marginal"]["e_p"]
        assert m["sigma"] == pytest.approx(scale * m1["sigma"], rel=1e-12)
        assert m["mean"] == pytest.approx(scale * m1["mean"], rel=1e-9)
        assert rows[scale]["recommendation"] == rows[1.0]["recommendation"]


def assert_close(a, b, key):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), key
        for k in a:
            assert_close(a[k], b[k], key)
    elif isinstance(a, list):
        assert len(a) == len(b), key
        for x, y in zip(a, b, strict=True):
            assert_close(x, y, key)
    else:
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), key


# ----------------------------------------------------------------------------- item 6


def _parquet(tmp_path, name, **columns) -> Path:
    path = tmp_path / name
    pq.write_table(pa.table(columns), path)
    return path


def test_parquet_int64_beyond_2_53_is_read_as_doubles(tmp_path, cli_here):
    rng = np.random.default_rng(3)
    big = (2**60 + rng.integers(-(2**58), 2**58, N)).astype(np.int64)
    path = _parquet(tmp_path, "i.parquet", e_p=pa.array(big), e_v=pa.array(rng.normal(size=N)))
    cfg = audit.audit_config(file=str(path), bootstrap="0")
    log = audit.load_log(cfg)
    assert np.array_equal(log.errors[:, 0], big.astype(float))
    status, _, err = cli_here("audit", path, "--bootstrap=0")
    assert status == 0, err


def test_parquet_uint64_is_read(tmp_path, capsys):
    rng = np.random.default_rng(4)
    values = rng.integers(0, 2**62, N).astype(np.uint64) * np.uint64(3)  # some above 2^63
    path = _parquet(tmp_path, "u.parquet", e_p=pa.array(values), e_v=rng.normal(size=N))
    log = audit.load_log(audit.audit_config(file=str(path), bootstrap="0"))
    assert np.array_equal(log.errors[:, 0], values.astype(float))


@pytest.mark.parametrize("kind", [pa.int64(), pa.uint64()])
def test_integer_estimates_and_truths_beyond_2_53_give_exact_errors(kind, tmp_path):
    """estimate - truth is formed in integers: 2^62 + 3 - 2^62 is 3, not 0."""
    rng = np.random.default_rng(5)
    truth = np.full(N, 2**62, dtype=np.int64)
    error = rng.integers(-50, 50, N)
    estimate = truth + error
    path = _parquet(
        tmp_path,
        "t.parquet",
        p_hat=pa.array(estimate).cast(kind),
        p=pa.array(truth).cast(kind),
        v_hat=rng.normal(size=N),
        v=np.zeros(N),
    )
    cfg = audit.audit_config(file=str(path), estimate="p_hat,v_hat", truth="p,v", bootstrap="0")
    log = audit.load_log(cfg)
    assert np.array_equal(log.errors[:, 0], error.astype(float))


def test_parquet_decimal_columns_are_numbers(tmp_path):
    rng = np.random.default_rng(6)
    e_p = np.round(rng.normal(size=N), 4)
    path = _parquet(
        tmp_path,
        "d.parquet",
        e_p=pa.array(e_p).cast(pa.decimal128(12, 4)),
        e_v=rng.normal(size=N),
    )
    log = audit.load_log(audit.audit_config(file=str(path), bootstrap="0"))
    assert np.allclose(log.errors[:, 0], e_p, rtol=0, atol=1e-12)


def _group_column_log(tmp_path, g) -> Path:
    rng = np.random.default_rng(7)
    return _parquet(
        tmp_path, "g.parquet", e_p=rng.normal(size=N), e_v=rng.normal(size=N), g=pa.array(g)
    )


def test_binary_group_labels_with_invalid_utf8_are_one_line(tmp_path, cli_here):
    labels = [b"clear", b"r\xffin"] * (N // 2)
    path = _group_column_log(tmp_path, pa.array(labels, pa.binary()))
    status, out, err = cli_here("audit", path, "--group-by", "g", "--bootstrap=0")
    assert_one_line(status, out, err, "--group-by", "column 'g'", "UTF-8", "data row 2")


def test_binary_group_labels_in_utf8_are_read(tmp_path, cli_here):
    path = _group_column_log(tmp_path, pa.array([b"clear", b"rain"] * (N // 2), pa.binary()))
    document = audit_json(cli_here, path, "--group-by", "g", "--bootstrap=0")
    assert [r["group"] for r in document["rows"]] == [None, "clear", "rain"]


@pytest.mark.parametrize(
    "g",
    [
        pa.array([{"x": 1, "y": "a"}, {"x": 2, "y": "b"}] * (N // 2)),
        pa.array([[1, 2], [3]] * (N // 2)),
        pa.array([{"k": 1}] * N, pa.map_(pa.string(), pa.int64())),
    ],
    ids=["struct", "list", "map"],
)
def test_nested_group_columns_are_one_line(g, tmp_path, cli_here):
    path = _group_column_log(tmp_path, g)
    status, out, err = cli_here("audit", path, "--group-by", "g", "--bootstrap=0")
    assert_one_line(status, out, err, "--group-by", "column 'g'", str(g.type).split("<")[0])


@pytest.mark.parametrize(
    "e_p",
    [
        pa.array([{"x": 1.0}] * N),
        pa.array([[1.0, 2.0]] * N),
        pa.array([b"\xff"] * N, pa.binary()),
    ],
    ids=["struct", "list", "binary"],
)
def test_nested_error_columns_are_one_line(e_p, tmp_path, cli_here):
    path = _parquet(tmp_path, "e.parquet", e_p=e_p, e_v=np.random.default_rng(8).normal(size=N))
    status, out, err = cli_here("audit", path, "--bootstrap=0")
    assert_one_line(status, out, err, "--errors", "column 'e_p' is not numeric")


# ----------------------------------------------------------------------------- item 7


def _cli(args, timeout=60, **kw):
    proc = subprocess.run(
        [sys.executable, "-m", "sim.cli", *map(str, args)],
        capture_output=True,
        timeout=timeout,
        **kw,
    )
    return proc.returncode, proc.stdout.decode(), proc.stderr.decode()


@pytest.fixture(scope="module")
def example_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("example") / "ex.csv"
    audit.write_example_log(path)
    return path


def test_a_fifo_nothing_writes_to_is_one_line_not_a_hang(tmp_path):
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    status, out, err = _cli(["audit", fifo, "--bootstrap=0"], timeout=30)
    assert_one_line(status, out, err, f"'{fifo}'", "FIFO")


def _feed(path_or_fd, data: bytes) -> threading.Thread:
    def write():
        if isinstance(path_or_fd, int):
            with os.fdopen(path_or_fd, "wb") as f:
                f.write(data)
        else:
            with open(path_or_fd, "wb") as f:
                f.write(data)

    thread = threading.Thread(target=write, daemon=True)
    thread.start()
    return thread


def _table_body(text: str) -> str:
    """The audit table without its first line (which names the file)."""
    return text.split("\n", 1)[1]


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_a_pipe_is_read_once_with_its_header(fmt, example_log, tmp_path):
    """`composim audit <(cat log)`: the same audit as of the file (the header is kept)."""
    if fmt == "parquet":
        source = tmp_path / "ex.parquet"
        pq.write_table(pacsv.read_csv(example_log), source)
    else:
        source = example_log
    args = ["--sigmas", "sigma_p,sigma_v", "--group-by", "regime", "--bootstrap=50"]
    status, expected, err = _cli(["audit", source, *args])
    assert status == 0, err
    read_end, write_end = os.pipe()
    _feed(write_end, source.read_bytes())
    try:
        status, out, err = _cli(
            ["audit", f"/dev/fd/{read_end}", *args], pass_fds=(read_end,), timeout=120
        )
    finally:
        os.close(read_end)
    assert status == 0, err
    assert _table_body(out) == _table_body(expected)


def test_a_fifo_with_a_writer_is_read_and_its_hash_recorded(example_log, tmp_path):
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    data = example_log.read_bytes()
    writer = _feed(fifo, data)
    out_dir = tmp_path / "run"
    status, _, err = _cli(["audit", fifo, "--bootstrap=20", "--out", out_dir], timeout=120)
    writer.join(5)
    assert status == 0, err
    manifest = json.loads((out_dir / "manifest.json").read_text())
    assert manifest["input"]["sha256"] == hashlib.sha256(data).hexdigest()


def test_a_socket_is_refused_in_one_line(tmp_path, cli_here):
    path = tmp_path / "s.csv"
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(path))
        status, out, err = cli_here("audit", path)
    assert_one_line(status, out, err, "socket", "not a log file")


def test_a_character_device_is_refused_in_one_line(tmp_path, cli_here):
    path = tmp_path / "zero.csv"
    try:
        os.mknod(path, stat.S_IFCHR | 0o600, os.makedev(1, 5))  # what /dev/zero is
    except (PermissionError, OSError):
        pytest.skip("cannot make a device node here")
    status, out, err = cli_here("audit", path)
    assert_one_line(status, out, err, "character device", "not a log file")


# ----------------------------------------------------------------------------- item 13

HOSTILE_LABELS = ["\x1b[31mred\x1b[0m", "two\nlines", "back\rspace", "rtl\u202eevil", "```"]
CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")


@pytest.fixture(scope="module")
def hostile_run(tmp_path_factory):
    """An audit with --out of a log whose group labels hold control characters."""
    d = tmp_path_factory.mktemp("labels")
    n = 400 * len(HOSTILE_LABELS)
    labels = np.array(HOSTILE_LABELS * 400)
    path = write(errors_table(n=n, g=labels), d / "labels.parquet")
    out = d / "run"
    status, table, err = _cli(
        ["audit", path, "--group-by", "g", "--bootstrap=0", "--out", out], timeout=120
    )
    assert status == 0, err
    return table, out


def test_labels_are_escaped_in_the_terminal_table(hostile_run):
    table, _ = hostile_run
    assert not CONTROL.search(table), repr(table)
    lines = table.split("\n")
    for escaped in ("\\x1b[31mred\\x1b[0m", "two\\nlines", "back\\rspace", "rtl\\u202eevil"):
        assert any(escaped in line for line in lines), escaped


def test_labels_are_escaped_in_audit_md_and_cannot_close_its_code_block(hostile_run):
    _, out = hostile_run
    text = (out / "audit.md").read_text()
    assert not CONTROL.search(text)
    fence = re.search(r"^(`{3,})$", text, re.M).group(1)
    closing = [i for i, line in enumerate(text.split("\n")) if line.startswith(fence)]
    assert len(closing) == 2  # the block's own fences, no label closes it
    assert "```" in text.split(fence)[1]  # the label is inside the block


def test_labels_stay_exact_in_json(hostile_run):
    _, out = hostile_run
    document = json.loads((out / "audit.json").read_text())
    assert {r["group"] for r in document["rows"]} == {None, *HOSTILE_LABELS}


def test_figure_titles_escape_labels():
    from viz.figures.audit import figure_text

    assert figure_text("a\nb$x^2$\x1b") == "a\\nb\\$x^2\\$\\x1b"


def test_a_label_with_mathtext_draws(tmp_path, cli_here):
    """'$' in a label is text, not a formula matplotlib would fail to parse."""
    labels = np.array(["$\\frac{$", "ok"] * (N // 2))
    path = write(errors_table(g=labels), tmp_path / "m.parquet")
    status, _, err = cli_here(
        "audit", path, "--group-by", "g", "--bootstrap=0", "--out", tmp_path / "o"
    )
    assert status == 0, err
    assert (tmp_path / "o" / "audit_scatter.png").is_file()


# ----------------------------------------------------------------------------- item 14


@pytest.mark.parametrize(
    ("options", "other"),
    [
        (["--group-by", "e_p"], "--errors"),
        (["--group-by", "sigma_v", "--sigmas", "sigma_p,sigma_v"], "--sigmas"),
        (["--group-by", "p", "--estimate", "p_hat,v_hat", "--truth", "p,v"], "--truth"),
    ],
)
def test_group_by_an_audited_column_names_group_by(options, other, tmp_path, cli_here):
    table = errors_table(p=np.zeros(N), v=np.zeros(N), p_hat=np.arange(N), v_hat=np.ones(N))
    path = write(table, tmp_path / "l.csv")
    status, out, err = cli_here("audit", path, *options)
    assert_one_line(status, out, err, "composim: error: --group-by: column", other)


def test_a_literal_nan_is_counted_as_nan_not_as_missing(tmp_path, cli_here):
    text = "e_p,e_v\n" + "".join(f"{np.sin(i):.4f},{np.cos(3 * i):.4f}\n" for i in range(30))
    path = tmp_path / "n.csv"
    path.write_text(text + "nan,0.1\nNaN,0.2\n-nan,0.3\nNA,0.4\n0.5,\n")
    status, out, err = cli_here("audit", path)
    assert_one_line(status, out, err, "5 of 35 rows", "e_p: 1 missing, 3 NaN", "e_v: 1 missing")


def test_sigmas_fit_alone_fits_every_module(tmp_path, cli_here):
    path = write(errors_table(), tmp_path / "l.csv")
    default = audit_json(cli_here, path, "--bootstrap=20")
    for sigmas in ("fit", "fit,fit", "FIT"):
        document = audit_json(cli_here, path, "--bootstrap=20", "--sigmas", sigmas)
        assert document["rows"] == default["rows"], sigmas
        assert document["input"]["sigma_source"] == {"e_p": "fitted", "e_v": "fitted"}


def test_sigmas_may_repeat_a_number_or_a_column(tmp_path, cli_here):
    path = write(errors_table(), tmp_path / "l.csv")
    document = audit_json(cli_here, path, "--bootstrap=0", "--sigmas", "0.5,0.5")
    assert document["input"]["sigma_source"] == {"e_p": "declared", "e_v": "declared"}
    document = audit_json(cli_here, path, "--bootstrap=0", "--sigmas", "sigma_p,sigma_p")
    assert document["input"]["sigma_source"] == {"e_p": "reported", "e_v": "reported"}


def test_one_sigma_for_two_modules_is_one_grammatical_line(tmp_path, cli_here):
    path = write(errors_table(), tmp_path / "l.csv")
    status, out, err = cli_here("audit", path, "--sigmas", "sigma_p")
    assert_one_line(status, out, err, "--sigmas: 1 entry for 2 modules (e_p, e_v)")


def test_help_says_what_sigmas_fit_alone_means(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["audit", "--help"])
    assert exit_.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "'fit' alone fits every module" in help_text
