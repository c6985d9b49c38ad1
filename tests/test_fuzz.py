"""Fuzzing the parsers and the command line: random option values, sweep files and logs.

Every example runs `sim.cli.main(argv)` in this process with small sizes. The only outcomes
allowed are success (exit 0) or bad input (exit 2 with exactly one line
`composim: error: ...`); never a traceback. The example budgets are fixed and the draws
derandomized, so the run is the same every time.
"""

from __future__ import annotations

import contextlib
import io
import signal
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from estimators.interfaces import canonical_interface_name
from sim import options as opt
from sim.cli import main
from sim.errors import UsageError
from sim.parallel.sweepfile import EXPERIMENTS, PARAMETERS, load_sweep

FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def run(argv: list[str]) -> tuple[int, str, str]:
    """`main(argv)` with stdout and stderr captured (hypothesis forbids capsys here)."""
    out, err = io.StringIO(), io.StringIO()
    handler = signal.getsignal(signal.SIGTERM)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            status = main(argv)
    finally:
        signal.signal(signal.SIGTERM, handler)
    return status, out.getvalue(), err.getvalue()


def assert_allowed(argv, status, err) -> None:
    """Success, or one line of bad input; never a traceback or an internal error."""
    assert "Traceback" not in err, (argv, err)
    assert status in (0, 2), (argv, status, err)
    if status == 2:
        assert err.startswith("composim: error: "), (argv, err)
        assert err.count("\n") == 1 and err.endswith("\n"), (argv, err)


# ----------------------------------------------------------------------------- values

SPECIAL = [
    "",
    " ",
    ",",
    ",,",
    "nan",
    "-nan",
    "inf",
    "-inf",
    "1e309",
    "-0",
    "0x10",
    "1_000",
    " 3 ",
    "\u0661",  # an Arabic-Indic digit: Python's float() reads it
    "1,1",
    "0.5,0.50",
    "1e-320",
    "9" * 40,
    "\n",
    "a\nb",
    "\x00",
    "all",
]
numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(min_value=-2, max_value=2).map(lambda x: f"{x:g}"),
    st.integers(min_value=-(10**20), max_value=10**20).map(str),
)
junk = st.one_of(st.sampled_from(SPECIAL), st.text(max_size=8), numbers)


def mostly(valid):
    """A valid value three times in four, junk otherwise."""
    return st.one_of(valid, valid, valid, junk)


def number_list(elements, max_size=3):
    return st.lists(elements, min_size=1, max_size=max_size).map(",".join)


def small_int(lo: int, hi: int):
    """A small valid count, or anything invalid (never a large valid count: slow)."""
    valid = st.integers(min_value=lo, max_value=hi).map(str)
    return st.one_of(
        valid,
        valid,
        valid,
        st.integers(max_value=lo - 1).map(str),
        st.sampled_from(SPECIAL),
        st.floats().map(repr),
    )


interface_names = st.sampled_from(
    [
        *("independence", "oracle", "empirical", "robust", "conformal", "budget:0.5", "budget:1"),
        *("budget:", "budget:2", "budget:nan", "oracle:1", "robst", "ORACLE", " oracle"),
    ]
)
model_options = {
    "--rho": number_list(mostly(st.floats(-1, 1).map(repr)), 2),
    "--sigma-p": mostly(st.floats(1e-13, 1e13).map(repr)),
    "--sigma-v": mostly(st.floats(1e-13, 1e13).map(repr)),
    "--marginals": st.one_of(
        st.sampled_from(["gaussian", "laplace", "uniform", "t:5", "t:4", "t:1e308"]), junk
    ),
    "--dependence": st.one_of(
        st.sampled_from(["gaussian", "clayton", "gumbel", "frank", "t:3", "t:2", "t:1e308"]),
        junk,
    ),
    "--seed": mostly(st.integers(0, 2**64).map(str)),
    "--format": st.sampled_from(["table", "json", "csv", "xml", ""]),
}
COMMANDS = {
    "openloop": {
        **model_options,
        "--interface": number_list(interface_names, 2),
        "--horizon": number_list(mostly(st.floats(-10, 10).map(repr)), 2),
        "--samples": small_int(2, 300),
        "--n-cal": small_int(3, 60),
        "--levels": number_list(mostly(st.floats(0, 1).map(repr)), 3),
        "--radius": mostly(st.floats(0, 1e13).map(repr)),
    },
    "closedloop": {
        **model_options,
        "--interface": number_list(interface_names, 2),
        "--alpha": number_list(mostly(st.floats(0, 1).map(repr)), 2),
        "--trials": small_int(1, 30),
        "--radius": mostly(st.floats(0, 1e13).map(repr)),
        "--engine": st.sampled_from(["batch", "batch", "pymunk", "Batch", ""]),
        "--max-steps": small_int(1, 40),
        "--n-cal": small_int(3, 60),
        "--chunk-trials": small_int(1, 50),
        "--temporal-phi": mostly(st.floats(0, 1).map(repr)),
    },
    "calibration": {
        **model_options,
        "--n-cal": number_list(small_int(3, 40), 2),
        "--reps": small_int(1, 5),
        "--tolerance": mostly(st.floats(0, 1).map(repr)),
        "--test-samples": small_int(1, 60),
        "--horizon": mostly(st.floats(-10, 10).map(repr)),
    },
    "trial": {
        **model_options,
        "--interface": st.one_of(st.just("all"), number_list(interface_names, 2)),
        "--index": small_int(0, 40),
        "--trials": small_int(1, 40),
        "--alpha": mostly(st.floats(0, 1).map(repr)),
        "--radius": mostly(st.floats(0, 1e13).map(repr)),
        "--max-steps": small_int(1, 40),
        "--n-cal": small_int(3, 60),
        "--temporal-phi": mostly(st.floats(0, 1).map(repr)),
    },
}
# Defaults the fuzz keeps small unless it draws the option itself (e.g. closedloop's 7 rho x
# 4 interfaces x 30000 trials).
SMALL = {
    "openloop": ["--samples=200", "--n-cal=50", "--rho=0.5", "--interface=oracle"],
    "closedloop": ["--trials=20", "--rho=0.5", "--interface=oracle", "--max-steps=40"],
    "calibration": ["--reps=3", "--test-samples=50", "--n-cal=25", "--rho=0.5"],
    "trial": ["--trials=30", "--interface=oracle", "--max-steps=40"],
}


@st.composite
def command_lines(draw):
    command = draw(st.sampled_from(sorted(COMMANDS)))
    choices = COMMANDS[command]
    chosen = draw(st.lists(st.sampled_from(sorted(choices)), max_size=4, unique=True))
    argv = [command, *SMALL[command]]
    for option in chosen:
        argv.append(f"{option}={draw(choices[option])}")
    if draw(st.booleans()) and command != "trial":
        argv += ["--out", "RUN"]  # replaced by a fresh directory
    if command == "closedloop" and any(a.startswith("--engine=pymunk") for a in argv):
        argv.append("--trials=3")  # the reference engine is slow; the last one counts
    return argv


@settings(FUZZ, max_examples=300)
@given(command_lines())
def test_random_options_exit_0_or_2(argv):
    with tempfile.TemporaryDirectory() as d:
        argv = [str(Path(d) / "run") if a == "RUN" else a for a in argv]
        status, _, err = run(argv)
    event(f"exit {status}")
    assert_allowed(argv, status, err)


@settings(FUZZ, max_examples=300)
@given(
    text=st.one_of(junk, number_list(junk, 4)),
    lo=st.one_of(st.none(), st.floats(-5, 5)),
    width=st.floats(0, 10),
    lo_open=st.booleans(),
    hi_open=st.booleans(),
    kind=st.sampled_from([float, int]),
)
def test_number_parsers_return_checked_values_or_one_usage_error(
    text, lo, width, lo_open, hi_open, kind
):
    hi = None if lo is None else lo + width
    for parse in (opt.number, opt.number_list):
        try:
            result = parse("--x", text, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, kind=kind)
        except UsageError as exc:
            assert str(exc).startswith("--x: "), exc
            continue
        values = result[0] if parse is opt.number_list else (result,)
        assert len(set(values)) == len(values)
        for v in values:
            assert isinstance(v, kind) and (kind is int or np.isfinite(v))
            if lo is not None:
                assert (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)


@settings(FUZZ, max_examples=300)
@given(st.one_of(interface_names, junk, st.text(max_size=12)))
def test_interface_names_parse_or_raise_value_error(name):
    try:
        canonical = canonical_interface_name(name)
    except ValueError as exc:
        assert "\n" not in str(exc) or "\n" in name
        return
    assert canonical_interface_name(canonical) == canonical


# ----------------------------------------------------------------------------- sweep files


def toml_text(value) -> str:
    """A TOML literal of a bool, int, float (nan, inf too), string or list of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if value != value:
            return "nan"
        return repr(value) if np.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return "[" + ", ".join(toml_text(v) for v in value) + "]"


toml_junk = st.one_of(
    st.integers(),
    st.floats(),
    st.booleans(),
    st.text(max_size=6),
    st.sampled_from(["oracle", "budget:0.5", "t:5", "clayton", "0.5"]),
)
# Per parameter: plausible values (and sometimes junk), small sizes only
PLAUSIBLE = {
    "rho": st.floats(-1, 1).map(lambda x: round(x, 2)),
    "interface": st.sampled_from(["independence", "oracle", "empirical", "robust", "budget:0.5"]),
    "alpha": st.floats(0, 1).map(lambda x: round(x, 3)),
    "trials": st.integers(-1, 30),
    "seed": st.integers(-1, 2**64),
    "radius": st.floats(0, 5),
    "sigma_p": st.floats(0, 2),
    "sigma_v": st.floats(0, 2),
    "n_cal": st.integers(1, 40),
    "max_steps": st.integers(0, 40),
    "marginals": st.sampled_from(["gaussian", "laplace", "t:5", "t:1", "x"]),
    "dependence": st.sampled_from(["gaussian", "clayton", "frank", "t:3", "x"]),
    "temporal_phi": st.floats(0, 1),
    "horizon": st.floats(-5, 5),
    "samples": st.integers(0, 300),
    "levels": st.lists(st.floats(0, 1), min_size=1, max_size=3),
    "reps": st.integers(0, 3),
    "tolerance": st.floats(0, 1),
    "test_samples": st.integers(0, 100),
    "scene": st.sampled_from(["", "crossing", "two-lanes", "nowhere", "diagonal"]),
    "combine": st.sampled_from(["product", "union", "max", "sum"]),
    "planner": st.sampled_from(["go-stop", "speed", "stop-go"]),
    "unknown": toml_junk,
}
SMALL_SIZES = {
    "closedloop": {"trials": 20, "max_steps": 40},
    "openloop": {"samples": 200, "n_cal": 50},
    "calibration": {"reps": 2, "test_samples": 100, "n_cal": 25},
}


@st.composite
def sweep_files(draw) -> str:
    experiment = draw(st.sampled_from([*EXPERIMENTS, *EXPERIMENTS, "nope", None]))
    own = sorted(PARAMETERS.get(experiment, {}))
    keys = draw(st.sampled_from([own, own, own, sorted(PLAUSIBLE)])) or sorted(PLAUSIBLE)
    lines = [] if experiment is None else [f'experiment = "{experiment}"']
    params = dict(SMALL_SIZES.get(experiment, {})) if draw(st.integers(0, 4)) else {}
    for key in draw(st.lists(st.sampled_from(keys), max_size=3, unique=True)):
        params[key] = draw(st.one_of(PLAUSIBLE[key], PLAUSIBLE[key], toml_junk))
    grid = {}
    for key in draw(st.lists(st.sampled_from(keys), max_size=2, unique=True)):
        grid[key] = draw(st.lists(st.one_of(PLAUSIBLE[key], toml_junk), max_size=3))
    zips = []
    for _ in range(draw(st.integers(0, 1))):
        group_keys = draw(st.lists(st.sampled_from(keys), max_size=2, unique=True))
        length = draw(st.integers(0, 2))
        zips.append({k: [draw(PLAUSIBLE[k]) for _ in range(length)] for k in group_keys})
    for name, table in (("params", params), ("grid", grid)):
        if table or draw(st.booleans()):
            lines.append(f"[{name}]")
            lines += [
                f"{k} = {toml_text(v)}"
                for k, v in table.items()
                if k in grid or k not in grid or name == "grid"
            ]
    for group in zips:
        lines.append("[[zip]]")
        lines += [f"{k} = {toml_text(v)}" for k, v in group.items()]
    if draw(st.integers(0, 5)) == 0:
        lines.append(draw(st.text(max_size=20)))  # anything at all, usually malformed
    return "\n".join(lines) + "\n"


def _small_enough(sweep) -> bool:
    """At most a second of work (the fuzz runs the sweeps it can load)."""
    work = 0
    for point in sweep.points:
        c = point.config
        work += getattr(c, "trials", 0) * 30 + getattr(c, "samples", 0) // 10
        work += getattr(c, "reps", 0) * getattr(c, "test_samples", 0) // 100
    return len(sweep.points) <= 40 and work <= 40_000


@settings(FUZZ, max_examples=150)
@given(sweep_files())
def test_random_sweep_files_load_or_refuse_in_one_line(text):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s.toml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        try:
            sweep = load_sweep(path)
        except UsageError as exc:
            event("refused")
            assert str(exc), text
            status, _, err = run(["sweep", str(path), "--out", str(Path(d) / "o")])
            assert status == 2, (text, err)
            assert_allowed(text, status, err)
            assert not (Path(d) / "o").exists()
            return
        if _small_enough(sweep):
            status, _, err = run(["sweep", str(path), "--out", str(Path(d) / "o")])
            event(f"ran: exit {status}")
            assert_allowed(text, status, err)


@settings(FUZZ, max_examples=60)
@given(st.binary(max_size=200))
def test_random_bytes_as_a_sweep_file(data):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "s.toml"
        path.write_bytes(data)
        status, _, err = run(["sweep", str(path), "--out", str(Path(d) / "o")])
        if status == 0:  # only a file that happens to be a valid, small sweep
            return
        assert_allowed(repr(data), status, err)


# ----------------------------------------------------------------------------- logs

COLUMNS = ["e_p", "e_v", "s", "g", "t", "e p", '"q"', ""]
cells = st.one_of(
    st.floats(-1e3, 1e3).map(lambda x: f"{x:.6g}"),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-(10**30), 10**30).map(str),
    st.sampled_from(["", "nan", "NaN", "inf", "-inf", "NA", "null", "1e309", '"', '"1,2"']),
    st.text(max_size=5),
)


@st.composite
def csv_logs(draw) -> str:
    """Mostly well-formed logs (so that audits run), with a few broken cells or rows."""
    header = draw(
        st.one_of(
            st.just(["e_p", "e_v"]),
            st.just(["e_p", "e_v", "s", "t", "g"]),
            st.lists(st.sampled_from(COLUMNS), min_size=1, max_size=5),
        )
    )
    n = draw(st.integers(0, 60))
    width = len(header)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    table = [[f"{x:.5f}" for x in row] for row in rng.normal(size=(n, width))]
    for row in table:
        for j, name in enumerate(header):
            if name == "g":
                row[j] = "ab"[int(rng.integers(2))]
            elif name == "s":
                row[j] = f"{abs(float(row[j])) + 0.1:.5f}"
    for _ in range(draw(st.sampled_from([0, 0, 0, 1, 3])) if n else 0):
        i, j = draw(st.integers(0, n - 1)), draw(st.integers(0, width - 1))
        if draw(st.integers(0, 4)):
            table[i][j] = draw(cells)
        else:
            table[i].append(draw(cells))  # a ragged row
    rows = [",".join(row) for row in table]
    return "\n".join([",".join(header), *rows]) + draw(st.sampled_from(["\n", "", "\r\n"]))


audit_options = st.lists(
    st.sampled_from(
        [
            ["--errors", "e_p,e_v"],
            ["--errors", "e_p,s,t"],
            ["--estimate", "e_p,e_v", "--truth", "s,t"],
            ["--sigmas", "s,fit"],
            ["--sigmas", "0.3,0.2"],
            ["--group-by", "g"],
            ["--group-by", "e_v"],
            ["--sigmas", "fit"],
            ["--horizon", "0,3"],
            ["--weights", "1,2"],
            ["--drop-missing"],
            ["--levels", "0.9"],
            ["--format", "json"],
            ["--format", "csv"],
        ]
    ),
    max_size=3,
)


@settings(FUZZ, max_examples=120)
@given(text=csv_logs(), extra=audit_options)
def test_random_csv_logs_audit_or_refuse_in_one_line(text, extra):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "log.csv"
        data = text.encode("utf-8", errors="surrogatepass")
        path.write_bytes(data)
        argv = ["audit", str(path), "--bootstrap", "10", *(a for group in extra for a in group)]
        status, _, err = run(argv)
        assert path.read_bytes() == data  # only read
    event(f"exit {status}")
    assert_allowed(argv, status, err)


@st.composite
def parquet_tables(draw) -> pa.Table:
    n = draw(st.integers(0, 40))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kinds = {
        "normal": lambda: pa.array(rng.normal(size=n)),
        "int": lambda: pa.array(rng.integers(-3, 3, n)),
        "constant": lambda: pa.array(np.ones(n)),
        "nan": lambda: pa.array(np.where(rng.random(n) < 0.2, np.nan, rng.normal(size=n))),
        "null": lambda: pa.array([None] * n, pa.float64()),
        "text": lambda: pa.array([str(x) for x in rng.normal(size=n)]),
        "bool": lambda: pa.array(rng.random(n) < 0.5),
        "list": lambda: pa.array([[1.0, 2.0]] * n),
        "huge": lambda: pa.array(rng.normal(size=n) * 1e300),
        "tiny": lambda: pa.array(rng.normal(size=n) * 1e-300),
        "bigint": lambda: pa.array(rng.integers(-(2**62), 2**62, n)),
        "uint64": lambda: pa.array(rng.integers(0, 2**63, n).astype(np.uint64) * np.uint64(2)),
        "bytes": lambda: pa.array([bytes(rng.integers(0, 256, 3).tolist()) for _ in range(n)]),
        "struct": lambda: pa.array([{"x": float(x)} for x in rng.normal(size=n)]),
    }
    names = draw(st.lists(st.sampled_from(COLUMNS), min_size=1, max_size=4, unique=True))
    return pa.table({name: kinds[draw(st.sampled_from(sorted(kinds)))]() for name in names})


@settings(FUZZ, max_examples=60)
@given(table=parquet_tables(), extra=audit_options)
def test_random_parquet_logs_audit_or_refuse_in_one_line(table, extra):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "log.parquet"
        pq.write_table(table, path)
        argv = ["audit", str(path), "--bootstrap", "10", *(a for group in extra for a in group)]
        status, _, err = run(argv)
    assert_allowed(argv, status, err)


@settings(FUZZ, max_examples=40)
@given(st.binary(max_size=300), st.sampled_from(["log.csv", "log.parquet", "log"]))
def test_random_bytes_as_a_log(data, name):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / name
        path.write_bytes(data)
        status, _, err = run(["audit", str(path), "--bootstrap", "0"])
    assert_allowed(repr(data), status, err)
