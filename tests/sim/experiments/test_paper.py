"""`composim paper`: the run directory, its determinism, the report's verdicts, the guards.

One quick run through the command line (module fixture) and one in-process quick run with
one worker and a perturbed copy of the paper's numbers serve most tests.
"""

from __future__ import annotations

import copy
import importlib.util
import io
import json
import math
import os
import platform
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.special import ndtr

from sim import report
from sim.cli.paper import StageLog, run_paper
from sim.experiments.checks import empirical_calibration_spread
from sim.experiments.openloop import openloop_details
from sim.experiments.paper import PaperConfig
from sim.io.reference import compare_run
from sim.io.results import load_results
from sim.io.rundir import RunDirectory
from sim.report import Estimate, half_unit_of, verdict
from sim.report.claims import FAILS, HOLDS, WITHIN_MC
from sim.stats import metrics
from sim.stats.calibration import probability_within_tolerance as exact_fraction_within

ROOT = Path(__file__).resolve().parents[3]
TABLES = (
    "table1.md",
    "table1.csv",
    "sensitivity.md",
    "sensitivity.csv",
    "calibration.md",
    "calibration.csv",
)
REPORTS = ("report.md", "summary.md", "summary.csv")
FIGURES = ("figure1.png", "figure2.png", "reliability.png")
STAGES = ("openloop", "calibration", "analytic", "closedloop", "sensitivity", "trials")
HAS_TRIAL_RECORDING = importlib.util.find_spec("viz.recordings.trial") is not None
HAS_BATCH_RECORDING = importlib.util.find_spec("viz.recordings.batch") is not None


def _composim(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """`composim paper --quick` into a fresh directory: (path, stderr)."""
    out = tmp_path_factory.mktemp("paper") / "quick"
    proc = _composim("paper", "--quick", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out, proc.stderr


@pytest.fixture(scope="module")
def perturbed_numbers():
    """The paper's numbers with every Table I and claim value moved by 10% (and +1)."""
    numbers = copy.deepcopy(report.load_paper_numbers())
    for row in numbers["table1"]:
        for key, _ in report.TABLE1_QUANTITIES:
            row[key] = 1.1 * row[key] + 1.0
    for claim in numbers["claim"]:
        claim["value"] = 1.1 * claim["value"] + 1.0
    return numbers


@pytest.fixture(scope="module")
def inline_run(tmp_path_factory, perturbed_numbers):
    """The quick run again, in this process, one worker, with perturbed paper numbers."""
    out = tmp_path_factory.mktemp("paper") / "inline"
    config = PaperConfig.protocol(quick=True)
    run = RunDirectory(out, command="paper", config=config.as_dict())
    original = report.render.load_paper_numbers
    report.render.load_paper_numbers = lambda: perturbed_numbers
    try:
        run_paper(config, run, workers=1, recordings=False, extension_figures=False)
    finally:
        report.render.load_paper_numbers = original
    run.finish()
    return out


# ----------------------------------------------------------------------------- the run


def test_quick_run_writes_every_file(quick_run):
    out, stderr = quick_run
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete"
    assert manifest["command"] == "paper"
    assert manifest["seed"] == 20260719
    for stage in (*STAGES, "tables", "report", "parquet", "figures", "total"):
        assert manifest["timings_s"][stage] >= 0.0
    expected = {"config.toml", "results.json", "trials.parquet", *TABLES, *REPORTS, *FIGURES}
    assert expected <= set(manifest["files"])
    for name in manifest["files"]:
        assert (out / name).is_file(), name
    for name in FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    recordings = {n for n in manifest["files"] if n.startswith("recordings/")}
    if HAS_TRIAL_RECORDING:
        trials = {n for n in recordings if "/trial_" in n}
        assert len(trials) == 2, recordings
    else:
        assert "viz.recordings.trial does not exist yet" in stderr
    if HAS_BATCH_RECORDING:
        assert {"recordings/closedloop.rrd", "recordings/openloop.rrd"} <= recordings
    else:
        assert "viz.recordings.batch does not exist yet" in stderr


def test_progress_lines_and_summary(quick_run):
    _, stderr = quick_run
    lines = stderr.splitlines()
    for stage in (*STAGES, "tables", "report", "figures"):
        assert any(line.startswith(f"paper: {stage} ") and " s" in line for line in lines), stage
    assert "\r" not in stderr  # not a TTY
    summary = next(line for line in lines if line.startswith("paper: wrote"))
    assert "table1.md" in summary and "report.md" in summary and "figure1.png" in summary


def test_stage_log_quiet_and_tty():
    quiet = io.StringIO()
    log = StageLog(quiet, quiet=True)
    log.start("openloop")
    log.done("openloop", 1.0)
    log.note("wrote")
    assert quiet.getvalue() == ""
    log.warn("skipped")
    assert "warning: skipped" in quiet.getvalue()

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    log = StageLog(tty)
    log.start("closedloop")
    log.done("closedloop", 2.5, "35 conditions")
    assert tty.getvalue().startswith("\rpaper: closedloop ...")
    assert tty.getvalue().rstrip().endswith("35 conditions")


def test_quick_is_labelled_in_every_output(quick_run):
    out, _ = quick_run
    for name in ("table1.md", "sensitivity.md", "calibration.md", "report.md", "summary.md"):
        first = (out / name).read_text().splitlines()[0]
        assert first.startswith("# ") and "QUICK RUN" in first, name
    results = load_results(out)
    assert results["protocol"] == "quick"
    assert {r["protocol"] for r in report.table1_rows(results)} == {"quick"}
    from viz.figures import paper as figures

    for name, draw in figures.FIGURES.items():
        fig = draw(results)
        assert fig._suptitle is not None and "QUICK RUN" in fig._suptitle.get_text(), name
        full = dict(results, protocol="paper", label="paper protocol")
        assert draw(full)._suptitle is None
        assert "QUICK" not in report.render_table1_md(full).splitlines()[0]


def test_rerun_is_bit_identical_whatever_the_workers(quick_run, inline_run):
    """Same seed, one worker instead of two, perturbed paper numbers: same tables, bit for bit."""
    out, _ = quick_run
    for name in ("results.json", *TABLES, "summary.csv", "trials.parquet", *FIGURES):
        assert (out / name).read_bytes() == (inline_run / name).read_bytes(), name
    # ... while the report, which compares against the numbers, does change.
    assert (out / "report.md").read_bytes() != (inline_run / "report.md").read_bytes()


def test_tables_render_again_from_the_run_directory(quick_run):
    out, _ = quick_run
    first = report.render_run_directory(out)
    second = report.render_run_directory(out)
    assert first == second
    for name, text in first.items():
        assert (out / name).read_text() == text, name


def test_table1_columns(quick_run):
    out, _ = quick_run
    header = (out / "table1.csv").read_text().splitlines()[0].split(",")
    required = [
        "rho",
        "interface",
        "future_coverage",
        "future_coverage_se",
        "nll",
        "brier",
        "ece",
        "collisions_per_10k",
        "collisions_per_10k_se",
        "swept_collisions_per_10k",
        "stop_steps",
        "stop_steps_se",
        "completion_time_s",
    ]
    assert set(required) <= set(header)
    results = load_results(out)
    rows = report.table1_rows(results)
    cfg = results["config"]
    assert len(rows) == len(cfg["rho"]) * (len(cfg["interfaces"]) + len(cfg["extensions"]))
    assert {r["group"] for r in rows if r["interface"] == "budget:0.5"} == {"extension"}
    sens = (out / "sensitivity.csv").read_text().splitlines()[0].split(",")
    assert sens[:7] == list(report.SENSITIVITY_KEYS)
    cal = (out / "calibration.csv").read_text().splitlines()[0].split(",")
    assert cal[0:3] == ["rho", "n_cal", "reps"] and "fraction_within_tolerance_se" in cal
    assert results["config"]["sensitivity"]["seed"] == 20260720


# ----------------------------------------------------------------------------- the paper numbers


def test_only_report_opens_the_paper_numbers():
    mentions = []
    for package in ("sim", "estimators", "planners", "viz"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if "paper_numbers" in path.read_text(encoding="utf-8"):
                mentions.append(path.relative_to(ROOT).as_posix())
    assert mentions == ["sim/report/__init__.py", "sim/report/numbers.py", "sim/report/render.py"]


def test_verdict_agrees_inside_and_differs_outside():
    mean = Estimate("x", value=10.0, se=0.1, kind="mean", n=1000)
    tol = 1.959963984540054 * 0.1 * math.sqrt(2) + 0.005
    assert verdict(10.0 + 0.99 * tol, 0.005, mean, n_paper=1000).agrees
    assert not verdict(10.0 + 1.01 * tol, 0.005, mean, n_paper=1000).agrees
    # a proportion uses the pooled two-sample binomial error, so zero counts still get one
    zero = Estimate("x", value=0.0, se=0.0, kind="proportion", n=30000, scale=1e4)
    assert verdict(0.7, 0.05, zero, n_paper=30000).agrees  # 2 events vs 0
    assert not verdict(10.0, 0.05, zero, n_paper=30000).agrees  # 30 events vs 0
    exact = Estimate("x", value=86.4944, se=0.0, kind="exact")
    assert verdict(86.49, half_unit_of("86.49"), exact).agrees
    assert not verdict(86.47, half_unit_of("86.47"), exact).agrees
    bound = Estimate("x", value=0.05, se=0.01, kind="mean", n=100)
    assert verdict(0.06, 0.005, bound, "le", 100).agrees
    assert not verdict(0.01, 0.005, bound, "le", 100).agrees
    assert verdict(0.2, 0.005, bound, "le", 100).agrees
    assert not verdict(0.2, 0.005, bound, "ge", 100).agrees
    assert half_unit_of("100\\%") == 0.5 and half_unit_of("over 92\\%") == 0.5
    assert half_unit_of("0.001") == 0.0005


def test_verdicts_are_computed_from_the_numbers(quick_run):
    results = load_results(quick_run[0])
    numbers = report.load_paper_numbers()

    def oracle_coverage_at_plus_09(nums):
        cs = report.compare_all(results, nums)
        return next(
            c
            for c in cs
            if c.source == "Table I"
            and c.quantity == "future_coverage"
            and c.spec["interface"] == "oracle"
            and c.spec["rho"] == 0.9
        )

    assert oracle_coverage_at_plus_09(numbers).agrees
    moved = copy.deepcopy(numbers)
    row = next(r for r in moved["table1"] if r["rho"] == 0.9 and r["interface"] == "oracle")
    row["future_coverage"] = 97.0
    c = oracle_coverage_at_plus_09(moved)
    assert not c.agrees and c.reason
    text = report.render_report(results, moved)
    assert "**differs**" in text and "97.00" in text


def test_the_eq5_misprint_is_found():
    """86.47 (Sec. II) is not what Eq. 5 gives with the stated constants: 86.49."""
    coverage = float(2 * ndtr(1.959963984540054 * math.sqrt(0.45 / 0.774)) - 1)
    assert round(100 * coverage, 2) == 86.49
    numbers = report.load_paper_numbers()
    claim = next(c for c in numbers["claim"] if c["id"] == "analytic_coverage_ind_rho+0.9")
    est = Estimate("x", 100 * coverage, 0.0, "exact")
    assert not verdict(claim["value"], half_unit_of(claim["printed"]), est).agrees


def test_every_claim_is_compared_and_every_qualitative_claim_checked(quick_run):
    results = load_results(quick_run[0])
    numbers = report.load_paper_numbers()
    for c in report.compare_all(results, numbers):
        assert c.estimates, c.source
        if not c.agrees:
            assert c.reason and c.category != "not compared", c.source
    for q in report.check_qualitative(results, numbers):
        assert q["holds"] is not None, q["id"]
        assert q["ours"]


def _verdicts(doc: dict, numbers: dict) -> dict:
    return {q["id"]: q for q in report.check_qualitative(doc, numbers)}


def test_qualitative_claims_are_judged_on_their_literal_words(quick_run):
    """ "The oracle remains within 0.03 percentage points of the target 95% coverage": an
    oracle 0.02 pp off holds, 0.037 pp off misses literally but within Monte Carlo error,
    1 pp off does not hold; so for the components' "within 0.06 percentage points"."""
    results = load_results(quick_run[0])
    numbers = report.load_paper_numbers()

    def oracle_off_by(deviation):
        doc = copy.deepcopy(results)
        for row in doc["openloop"]:
            if row["interface"] == "oracle":
                row["coverage"]["0.95"] = 0.95 + (deviation if row["rho"] == 0.9 else 0.0)
        return doc

    def component_off_by(deviation):
        doc = copy.deepcopy(results)
        for comp in doc["components"]:
            for module in ("position", "velocity"):
                comp[module] = {lv: float(lv) for lv in comp[module]}
            comp["velocity"]["0.95"] += deviation if comp["rho"] == -0.3 else 0.0
        return doc

    cases = (
        ("oracle_calibrated_all_rho", oracle_off_by, (0.0002, 0.00037, 0.01)),
        ("component_marginals_invariant_in_rho", component_off_by, (0.0005, 0.0007, 0.01)),
    )
    for claim, perturbed, deviations in cases:
        for deviation, expected in zip(deviations, (HOLDS, WITHIN_MC, FAILS), strict=True):
            q = _verdicts(perturbed(deviation), numbers)[claim]
            assert q["verdict"] == expected, (claim, deviation, q["ours"])
            assert q["holds"] == (expected == HOLDS) and q["within_mc"] == (expected != FAILS)
    # the quick run's own oracle is 0.26 pp off: within its Monte Carlo error, not literally
    q = _verdicts(results, numbers)["oracle_calibrated_all_rho"]
    assert q["verdict"] == WITHIN_MC and q["holds"] is False


def test_summaries_count_literal_and_monte_carlo_verdicts_apart(quick_run):
    """summary.md and report.md say how many claims hold literally and how many only within
    Monte Carlo error, and the qualitative table marks the latter so."""
    out, _ = quick_run
    results = load_results(out)
    qualitative = report.check_qualitative(results, report.load_paper_numbers())
    counts = {v: sum(q["verdict"] == v for q in qualitative) for v in (HOLDS, WITHIN_MC, FAILS)}
    assert counts[WITHIN_MC] > 0 and sum(counts.values()) == len(qualitative)
    for q in qualitative:
        assert q["within_mc"] or not q["holds"], q["id"]  # literal implies within MC error
    phrase = (
        f"{counts[HOLDS]} of {len(qualitative)} hold literally; {counts[WITHIN_MC]} within "
        f"Monte Carlo error, not literally; {counts[FAILS]} do not hold"
    )
    assert phrase in (out / "summary.md").read_text()
    text = (out / "report.md").read_text()
    assert phrase in text
    row = next(
        line for line in text.splitlines() if line.startswith("| `oracle_calibrated_all_rho`")
    )
    assert "holds within Monte Carlo error, not literally" in row


# ----------------------------------------------------------------------------- the numbers


def test_openloop_rows_agree_with_the_closed_forms(quick_run):
    """Coverage vs Eq. 5 and NLL vs 0.5 [log(2 pi s^2) + s_true^2 / s^2], within 4 MC SE."""
    results = load_results(quick_run[0])
    ol = results["config"]["openloop"]
    h = ol["horizon"][0]
    for row in results["openloop"]:
        rho = row["rho"]
        true_var = ol["sigma_p"] ** 2 + h * h * ol["sigma_v"] ** 2 + 2 * h * rho * 0.3 * 0.2
        s_i = math.sqrt(row["variance"])
        for lv, p in row["coverage"].items():
            c = float(metrics.analytic_coverage(s_i, math.sqrt(true_var), float(lv)))
            assert c == pytest.approx(row["analytic_coverage"][lv], abs=1e-12)
            se = math.sqrt(c * (1 - c) / row["samples"])
            assert abs(p - c) <= 4 * max(se, 1.0 / row["samples"]), (rho, row["interface"], lv)
        nll = float(metrics.expected_gaussian_nll(row["variance"], true_var))
        assert abs(row["nll"] - nll) <= 4 * row["nll_se"], (rho, row["interface"])
    for comp in results["components"]:
        for module in ("position", "velocity"):
            for lv, p in comp[module].items():
                se = math.sqrt(float(lv) * (1 - float(lv)) / results["config"]["samples"])
                assert abs(p - float(lv)) <= 4 * se


def test_openloop_details_reproduce_the_rows_bit_for_bit():
    from sim.experiments.openloop import OpenLoopSamples, run_openloop

    config = replace(PaperConfig.protocol(quick=True).openloop(), samples=4000, rho=(-0.9, 0.3))
    rows = run_openloop(config)
    samples = OpenLoopSamples.draw(config)
    for rho in config.rho:
        details = openloop_details(config, rho, samples)["interfaces"]
        for row in (r for r in rows if r["rho"] == rho):
            d = details[row["interface"]]
            assert d["brier"] == row["brier"] and d["ece"] == row["ece"]
            counts = np.array(d["reliability"]["counts"])
            assert counts.sum() == config.samples


def test_finite_calibration_matches_the_chi2_law(quick_run):
    results = load_results(quick_run[0])
    for row in results["calibration"]:
        exact = row["exact_fraction_within_tolerance"]
        se = math.sqrt(max(exact * (1 - exact), 1e-4) / row["reps"])
        assert abs(row["fraction_within_tolerance"] - exact) <= 4 * se, row
    assert exact_fraction_within(250, 0.95, 0.02) == pytest.approx(0.945, abs=0.002)
    assert exact_fraction_within(1000, 0.95, 0.02) == pytest.approx(0.9997, abs=0.0005)
    spread = empirical_calibration_spread(1000, 0.95)
    z = spread["z"]
    delta = math.exp(-z * z / 2) / math.sqrt(2 * math.pi) * z * math.sqrt(2 / 999)
    assert spread["coverage_sd"] == pytest.approx(delta, rel=0.05)


def test_instructive_trials_follow_their_rules(quick_run):
    import pyarrow.parquet as pq

    out, _ = quick_run
    results = load_results(out)
    table = pq.read_table(out / "trials.parquet")
    cols = {k: table.column(k).to_numpy(zero_copy_only=False) for k in table.column_names}
    main = cols["suite"] == "main"

    def outcomes(rho, name, key):
        sel = main & np.isclose(cols["rho"], rho) & (cols["interface"] == name)
        order = np.argsort(cols["trial"][sel])
        return cols[key][sel][order]

    first, longest = results["instructive_trials"]
    hits = np.flatnonzero(
        outcomes(0.9, "independence", "collided") & ~outcomes(0.9, "oracle", "collided")
    )
    assert first["index"] == (int(hits[0]) if hits.size else None)
    extra = outcomes(-0.9, "independence", "stop_steps").astype(int) - outcomes(
        -0.9, "oracle", "stop_steps"
    ).astype(int)
    assert longest["index"] == int(np.argmax(extra))
    for t in results["instructive_trials"]:
        if t["index"] is not None:
            assert t["replay_matches_batch"], t


# ----------------------------------------------------------------------------- the boundaries


def test_sim_paper_imports_neither_viz_nor_matplotlib():
    code = (
        "import sys, sim.experiments.paper, sim.report; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('viz', 'matplotlib', 'rerun')]; "
        "assert not bad, bad"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    proc = _composim("paper", "--workers", "0", "--out", str(tmp_path / "x"))
    assert proc.returncode == 2
    assert proc.stderr.startswith("composim: error: --workers") and proc.stderr.count("\n") == 1
    existing = tmp_path / "exists"
    existing.mkdir()
    proc = _composim("paper", "--quick", "--out", str(existing))
    assert proc.returncode == 2 and "--force" in proc.stderr
    assert not (tmp_path / "x").exists()


def test_variance_response_at_ratio_one_is_the_oracle(quick_run):
    """The variance response (behind the calibration-draw reasons) at r = 1 is the oracle."""
    results = load_results(quick_run[0])
    for row in results["variance_response"]:
        if row["ratio"] != 1.0:
            continue
        oracle = next(
            r for r in results["openloop"] if r["rho"] == row["rho"] and r["interface"] == "oracle"
        )
        for key in ("nll", "brier", "ece"):
            assert row[key] == pytest.approx(oracle[key], rel=1e-9, abs=1e-12), key
        assert row["coverage"] == pytest.approx(oracle["coverage"]["0.95"], abs=1e-9)


def test_quick_run_results_are_pinned(quick_run):
    """The results files of `paper --quick` hold the pinned reference's numbers: byte for
    byte in the reference's environment, within the cross-machine tolerance in any other.

    A change that moves any number must say so and write the reference anew
    (`make reference`: runs/reference/quick and runs/reference/paper, which
    `make paper-check` compares the full run with).
    """
    out, _ = quick_run
    comparison = compare_run(out)
    assert comparison.reference == ROOT / "runs" / "reference" / "quick"
    assert comparison.environment is not None  # the manifest records it
    assert comparison.holds, "\n".join(comparison.summary())
    assert comparison.ok, "\n".join(comparison.summary())  # bytes, in its own environment


OTHER_KERNEL = "Prescott"  # an OpenBLAS kernel every x86-64 CPU runs (SSE3)


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="x86-64 kernels")
def test_quick_numbers_under_another_blas_kernel_are_within_tolerance(tmp_path):
    """The quick run's numbers computed with another OpenBLAS kernel (another summation
    order, as on another CPU) are within tolerance of the reference: a pin that only one
    machine's kernel meets fails here, on any developer's machine."""
    out = tmp_path / "quick"
    code = (
        "import sys; from pathlib import Path; from sim.cli.paper import run_paper; "
        "from sim.experiments.paper import PaperConfig; from sim.io.rundir import RunDirectory; "
        "run = RunDirectory(Path(sys.argv[1]), command='paper', "
        "config=PaperConfig.protocol(quick=True).as_dict()); "
        "run_paper(PaperConfig.protocol(quick=True), run, recordings=False, "
        "paper_figures=False, extension_figures=False); run.finish()"
    )
    env = {**os.environ, "OPENBLAS_CORETYPE": OTHER_KERNEL}
    proc = subprocess.run(
        [sys.executable, "-c", code, str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    comparison = compare_run(out)
    kernels = {b["architecture"] for b in comparison.environment["blas"]}
    assert kernels and kernels <= {"Katmai", "Prescott"}, kernels  # the kernel asked for ran
    assert comparison.holds, "\n".join(comparison.summary())
