"""`composim audit`: the statistics against closed forms and known truths, and bad input.

Statistical checks count how often an interval covers the known truth over repeated
synthetic logs; the count must lie in the central 99.9% range of Binomial(REPS, 0.95).
"""

import hashlib
import json
from dataclasses import replace

import numpy as np
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from scipy import stats

from estimators.interfaces import Budget, Independence, Oracle, Robust
from estimators.modules import MarginalReport
from sim import audit
from sim.audit import coverage
from sim.experiments.calibration import CalibrationStudyConfig, run_calibration_study
from sim.io.formats import to_json

REPS = 200
Z95 = stats.norm.ppf(0.975)


def binomial_range(reps: int, p: float = 0.95) -> tuple[int, int]:
    """Central 99.9% range of Binomial(reps, p)."""
    return int(stats.binom.ppf(0.0005, reps, p)), int(stats.binom.isf(0.0005, reps, p))


def gaussian_errors(rng, n, rho, sigma_p=0.3, sigma_v=0.2):
    """SPEC section 2: e_p = sigma_p z1, e_v = sigma_v (rho z1 + sqrt(1 - rho^2) z2)."""
    z = rng.standard_normal((2, n))
    sigma_p, sigma_v = np.broadcast_to(sigma_p, n), np.broadcast_to(sigma_v, n)
    return np.stack(
        [sigma_p * z[0], sigma_v * (rho * z[0] + np.sqrt(1 - rho * rho) * z[1])], axis=1
    )


def synthetic_log(errors, sigma=None, groups=None, labels=()):
    n, k = errors.shape
    sources = ("fitted",) * k if sigma is None else ("reported",) * k
    return audit.AuditLog(
        path="synthetic",
        file_format="csv",
        rows_read=n,
        rows_dropped=0,
        errors=errors,
        sigma=np.full((n, k), np.nan) if sigma is None else sigma,
        sigma_source=sources,
        groups=groups,
        group_labels=labels,
    )


def config(**kw):
    kw.setdefault("modules", ("e_p", "e_v"))
    kw.setdefault("errors", kw["modules"])
    return audit.AuditConfig(file="synthetic", **kw)


# ----------------------------------------------------------------------------- intervals


@pytest.mark.parametrize("n", [20, 100, 1000])
@pytest.mark.parametrize("rho", [-0.9, -0.4, 0.0, 0.3, 0.8])
def test_fisher_interval_covers_rho_at_the_nominal_rate(rho, n):
    """rho_ci (Fisher z) covers the true rho in about 95% of 200 synthetic logs."""
    rng = np.random.default_rng([int(1000 * (rho + 1)), n])
    e = np.stack([gaussian_errors(rng, n, rho) for _ in range(REPS)])
    c = np.einsum("rni,rnj->rij", e - e.mean(1, keepdims=True), e - e.mean(1, keepdims=True))
    r = c[:, 0, 1] / np.sqrt(c[:, 0, 0] * c[:, 1, 1])
    lo, hi = audit.fisher_interval(r, n)
    covers = int(np.count_nonzero((lo <= rho) & (rho <= hi)))
    low, high = binomial_range(REPS)
    assert low <= covers <= high, f"{covers} of {REPS} covers"


def true_coverages(a, rho, level=0.95):
    """Closed-form coverage of independence and robust under the true law, row-averaged."""
    z = stats.norm.ppf(0.5 * (1 + level))
    true = a[:, 0] ** 2 + a[:, 1] ** 2 + 2 * rho * a[:, 0] * a[:, 1]
    independence = a[:, 0] ** 2 + a[:, 1] ** 2
    robust = (np.abs(a[:, 0]) + np.abs(a[:, 1])) ** 2
    return {
        name: float(np.mean(2 * stats.norm.cdf(z * np.sqrt(v / true)) - 1))
        for name, v in (("independence", independence), ("robust", robust))
    }


@pytest.mark.parametrize(
    ("rho", "n", "reported"),
    [(-0.6, 300, False), (0.8, 1000, False), (0.5, 500, True)],
    ids=["negative-fitted", "positive-fitted", "positive-reported"],
)
def test_bootstrap_intervals_cover_the_truth_at_the_nominal_rate(rho, n, reported):
    """Over 200 logs: the bootstrap rho interval and the plug-in coverage intervals of
    independence and robust cover their closed forms (2 Phi(z_c s_I / s_true) - 1 under
    the true law) at about 95%, with fitted sigmas and with per-row reported sigmas."""
    h = 3.0
    cfg = config(levels=("0.95",), bootstrap=200, horizon=(h,), weights=((1.0, h),))
    covers = {"rho": 0, "independence": 0, "robust": 0}
    for rep in range(REPS):
        rng = np.random.default_rng([rep, n, int(reported)])
        if reported:
            sigma = np.stack([rng.uniform(0.2, 0.4, n), rng.uniform(0.1, 0.3, n)], axis=1)
            log = synthetic_log(gaussian_errors(rng, n, rho, sigma[:, 0], sigma[:, 1]), sigma)
            a = sigma * [1.0, h]
        else:
            log = synthetic_log(gaussian_errors(rng, n, rho))
            a = np.array([[0.3, 0.2 * h]])
        row = audit.run_audit(replace(cfg, seed=rep), log).rows[0]
        lo, hi = row["rho_ci_bootstrap"]
        covers["rho"] += lo <= rho <= hi
        truth = true_coverages(a, rho)
        for name in ("independence", "robust"):
            lo, hi = row["coverage_ci"][name]["0.95"]
            covers[name] += lo <= truth[name] <= hi
    low, high = binomial_range(REPS)
    for name, count in covers.items():
        assert low <= count <= high, f"{name}: {count} of {REPS} covers"


def test_plug_in_coverage_matches_the_analytic_formula_on_a_long_log():
    """At the paper's point (rho = 0.9, h = 3 s) and n = 200,000, the independence
    coverage interval holds 2 Phi(z_c s_ind / s_true) - 1 = 86.49% and is narrow."""
    rng = np.random.default_rng(5)
    log = synthetic_log(gaussian_errors(rng, 200_000, 0.9))
    row = audit.run_audit(config(bootstrap=300), log).rows[0]
    truth = true_coverages(np.array([[0.3, 0.6]]), 0.9)["independence"]
    assert truth == pytest.approx(0.86494, abs=1e-5)
    lo, hi = row["coverage_ci"]["independence"]["0.95"]
    assert lo <= truth <= hi
    assert hi - lo < 0.005
    lo, hi = row["empirical_coverage_ci"]["independence"]["0.95"]
    assert lo <= truth <= hi
    ratio = 1 + 2 * 0.9 * 0.3 * 0.6 / (0.09 + 0.36)
    assert row["variance_ratio"] == pytest.approx(ratio, rel=0.01)
    assert row["coverage"]["oracle"]["0.95"] == 0.95
    assert "report the e_p-e_v cross-covariance; independence covers 86." in row["recommendation"]


def test_block_bootstrap_keeps_the_row_bootstrap_spread():
    """Above BOOTSTRAP_UNITS rows the resampled block sums give the same spread of rho as
    resampling rows, and both match the delta-method standard error (1 - rho^2) / sqrt(n)."""
    n, rho = 20_000, 0.6
    u = gaussian_errors(np.random.default_rng(9), n, rho)

    def rho_sd(units, seed):
        c = audit.bootstrap_covariances(u, 1000, np.random.default_rng(seed), units=units)
        return np.std(c[:, 0, 1] / np.sqrt(c[:, 0, 0] * c[:, 1, 1]))

    rows, blocks = rho_sd(n, 1), rho_sd(1024, 2)
    assert blocks / rows == pytest.approx(1.0, abs=0.1)
    assert rows == pytest.approx((1 - rho * rho) / np.sqrt(n), rel=0.1)


# ----------------------------------------------------------------------------- closed forms


def test_within_tolerance_closed_form_matches_the_calibration_study():
    """P(|coverage - 95%| <= 2 points) of a covariance fitted on n rows, chi-square closed
    form, against the paper's finite joint calibration study (400 repetitions)."""
    n_cal = (25, 100, 250)
    reps = 400
    study = run_calibration_study(
        CalibrationStudyConfig(rho=(0.9,), n_cal=n_cal, reps=reps, test_samples=200)
    )
    for row in study:
        p = audit.probability_within_tolerance(row["n_cal"], 0.95, 0.02)
        k = round(row["fraction_within_tolerance"] * reps)
        assert stats.binomtest(k, reps, p).pvalue > 0.001, (row["n_cal"], k / reps, p)


def test_rows_needed_is_the_smallest_n_reaching_the_target():
    needed = audit.rows_needed(0.95, 0.02)
    assert audit.probability_within_tolerance(needed, 0.95, 0.02) >= 0.9
    assert audit.probability_within_tolerance(needed - 1, 0.95, 0.02) < 0.9
    assert audit.rows_needed(0.95, 0.02, kurtosis=3.0) > 2 * needed  # heavy tails need more


@pytest.mark.parametrize(
    ("sp", "sv", "h", "rho", "bound"), [(0.3, 0.2, 3.0, 0.9, 0.5), (1.2, 0.05, -2.0, -0.4, 0.9)]
)
def test_interface_variances_match_the_registry(sp, sv, h, rho, bound):
    """For two modules the audit's interface variances are the registry's closed forms."""
    reports = MarginalReport(sp, sv)
    a = np.array([sp, h * sv])
    got = audit.interface_variances(a, np.array([[1.0, bound], [bound, 1.0]]))
    assert got["independence"] == pytest.approx(Independence(reports).composed_variance(h))
    assert got["robust"] == pytest.approx(Robust(reports).composed_variance(h))
    assert got["budget"] == pytest.approx(Budget(reports, bound).composed_variance(h))
    truth = coverage._quad(a, np.array([[1.0, rho], [rho, 1.0]]))
    assert truth == pytest.approx(Oracle(reports, rho).composed_variance(h))


def test_small_statistics_by_hand():
    lo, hi = audit.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-5)
    lo, hi = audit.wilson_interval(95, 100)
    assert (lo, hi) == pytest.approx((0.88825, 0.97845), abs=1e-4)
    np.testing.assert_allclose(audit.holm([0.01, 0.04, 0.03]), [0.03, 0.06, 0.06])
    assert audit.bartlett_sphericity(np.eye(3), 50)[2] == pytest.approx(1.0)
    assert audit.correlation_p_value(0.0, 30) == pytest.approx(1.0)
    q, df, p = audit.correlation_homogeneity([0.5, 0.5, 0.5], [50, 80, 100])
    assert (q, df, p) == pytest.approx((0.0, 2, 1.0))


# ----------------------------------------------------------------------------- regimes


@pytest.fixture(scope="module")
def example_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("audit") / "example.csv"
    audit.write_example_log(path)
    return path


def test_example_audit_finds_the_two_regimes(example_csv):
    """rain (rho 0.8) and clear (rho 0.1): each interval covers its truth, equality of the
    correlations is rejected, both groups are flagged, and rain must report the
    cross-covariance."""
    cfg = audit.audit_config(
        file=str(example_csv), sigmas="sigma_p,sigma_v", group_by="regime", bootstrap="300"
    )
    result = audit.run_audit(cfg, audit.load_log(cfg))
    rows = {r["group"]: r for r in result.rows}
    assert set(rows) == {None, "clear", "rain"}
    for group, rho in audit.EXAMPLE_REGIMES.items():
        lo, hi = rows[group]["rho_ci"]
        assert lo <= rho <= hi
        assert rows[group]["dependence_differs"] is True
    assert result.homogeneity["p_value"] < 1e-10
    assert rows["rain"]["recommendation"].startswith("report the e_p-e_v cross-covariance")
    assert "calibrate per group" in rows[None]["recommendation"]
    assert rows["rain"]["coverage"]["independence"]["0.95"] < 0.9


def test_parquet_estimate_truth_and_errors_agree(example_csv, tmp_path):
    """The same log as Parquet gives the same rows; --estimate/--truth pairs give the errors."""
    parquet = tmp_path / "example.parquet"
    pq.write_table(pacsv.read_csv(example_csv), parquet)
    common = {"sigmas": "sigma_p,sigma_v", "bootstrap": "50"}
    rows = []
    for file, extra in (
        (example_csv, {}),
        (parquet, {}),
        (parquet, {"estimate": "p_hat,v_hat", "truth": "p,v"}),
    ):
        cfg = audit.audit_config(file=str(file), **common, **extra)
        rows.append(audit.run_audit(cfg, audit.load_log(cfg)).rows[0])
    assert to_json(rows[0]) == to_json(rows[1])
    assert rows[2]["rho"] == pytest.approx(rows[0]["rho"], abs=1e-4)


def test_k_modules_with_weight_vectors():
    """Three modules, two weight vectors: correlation matrix, Bartlett, per-pair Holm."""
    rng = np.random.default_rng(3)
    R = np.array([[1.0, 0.6, 0.0], [0.6, 1.0, 0.0], [0.0, 0.0, 1.0]])
    e = rng.standard_normal((4000, 3)) @ np.linalg.cholesky(R).T * [0.3, 0.2, 0.5]
    cfg = audit.audit_config(
        file="synthetic", errors="a,b,c", weights=["1,2,1;1,0,-1"], bootstrap="200"
    )
    rows = audit.run_audit(cfg, synthetic_log(e)).rows
    assert [r["weights"] for r in rows] == [[1.0, 2.0, 1.0], [1.0, 0.0, -1.0]]
    row = rows[0]
    assert row["horizon"] is None and "rho" not in row
    assert row["independence_test"] == "bartlett" and row["p_value_independence"] < 1e-10
    ci = np.array(row["correlation_ci"])
    assert np.all((ci[..., 0] <= R) & (ci[..., 1] >= R))
    assert row["p_value_pairs"][0][1] < 1e-10
    assert "the a-b cross-covariance" in row["recommendation"]
    # weights (1, 0, -1) skip b: a and c are independent, so independence is adequate
    assert rows[1]["recommendation"].startswith("independence is adequate")


def test_small_samples_warn_with_the_rows_needed():
    e = gaussian_errors(np.random.default_rng(4), 60, 0.5)
    row = audit.run_audit(config(bootstrap=100), synthetic_log(e)).rows[0]
    needed = audit.rows_needed(0.95, 0.02, max(row["excess_kurtosis"], 0.0))
    assert row["n_needed"] == needed > 60
    assert any(w.startswith("small sample") and f"{needed} rows" in w for w in row["warnings"])


def test_same_seed_same_rows_other_seed_other_bootstrap():
    e = gaussian_errors(np.random.default_rng(6), 500, 0.4)
    runs = [
        audit.run_audit(config(seed=s, bootstrap=200), synthetic_log(e)).rows for s in (1, 1, 2)
    ]
    assert to_json({"rows": runs[0]}) == to_json({"rows": runs[1]})
    assert runs[0][0]["rho_ci_bootstrap"] != runs[2][0]["rho_ci_bootstrap"]
    assert runs[0][0]["rho_ci"] == runs[2][0]["rho_ci"]


# ----------------------------------------------------------------------------- command line


def sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_cli_example_then_audit_writes_a_run_directory(cli_here, tmp_path):
    log = tmp_path / "log.csv"
    status, _, err = cli_here("audit", "--example", str(log))
    assert status == 0, err
    assert "composim audit" in err
    before = sha256(log)
    out = tmp_path / "run"
    args = ("audit", str(log), "--sigmas", "sigma_p,sigma_v", "--group-by", "regime")
    status, stdout, err = cli_here(
        *args, "--horizon", "1,3", "--bootstrap", "100", "--format", "json", "--out", str(out)
    )
    assert status == 0, err
    assert sha256(log) == before  # the audit never modifies its input
    document = json.loads(stdout)
    assert set(document) >= {"config", "rows"}
    row = document["rows"][0]
    for key in (
        "group",
        "horizon",
        "n",
        "rho",
        "rho_ci",
        "p_value_independence",
        "variance_ratio",
        "coverage",
        "coverage_ci",
        "recommendation",
    ):
        assert key in row
    assert set(row["coverage"]) == set(audit.INTERFACE_NAMES)
    assert len(document["rows"]) == 6  # (all, clear, rain) x (h = 1, 3)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete"
    assert manifest["input"]["sha256"] == before
    for name in (
        "config.toml",
        "audit.md",
        "audit.json",
        "audit_scatter.png",
        "audit_coverage_levels.png",
        "audit_coverage_horizon.png",
    ):
        assert (out / name).is_file(), name
    assert json.loads((out / "audit.json").read_text())["rows"] == document["rows"]
    status, table, err = cli_here(*args, "--bootstrap", "0")
    assert status == 0, err
    assert "Recommendations" in table and "fitted" not in table.split("\n")[1]
    status, _, err = cli_here("audit", "--example", str(log))
    assert status == 2 and "already exists" in err


def test_table_says_when_sigmas_are_fitted(example_csv):
    cfg = audit.audit_config(file=str(example_csv), bootstrap="0")
    log = audit.load_log(cfg)
    table = audit.audit_table(audit.audit_document(cfg, log, audit.run_audit(cfg, log)))
    assert "sigmas: e_p fitted as its sample standard deviation" in table
    assert "Recommendations" in table


def _write(path, text: str):
    path.write_text(text)
    return path


def _rows(n: int, fmt=lambda i: f"{0.1 * ((i * 7) % 11) - 0.5:.3f},{0.05 * ((i * 5) % 13):.3f}"):
    return "e_p,e_v\n" + "".join(fmt(i) + "\n" for i in range(n))


BAD_INPUT = {
    "missing-file": (lambda d: ["audit", str(d / "nope.csv")], "does not exist"),
    "directory": (lambda d: ["audit", str(d)], "is a directory"),
    "empty-file": (lambda d: ["audit", str(_write(d / "e.csv", ""))], "is empty"),
    "header-only": (lambda d: ["audit", str(_write(d / "h.csv", "e_p,e_v\n"))], "no data rows"),
    "binary": (
        lambda d: ["audit", str(_write(d / "b.csv", "\x00\x01garbage\x00"))],
        "neither Parquet nor CSV",
    ),
    "corrupt-parquet": (
        lambda d: ["audit", str(_write(d / "c.parquet", "PAR1 not really"))],
        "cannot read",
    ),
    "missing-column": (
        lambda d: ["audit", str(_write(d / "m.csv", "t,e_p,speed\n" + "1,0.1,2\n" * 12))],
        ("column 'e_v' is not in", "available: t, e_p, speed"),
    ),
    "non-numeric": (
        lambda d: [
            "audit",
            str(_write(d / "t.csv", _rows(20) + "0.1,fast\n")),
        ],
        "column 'e_v' is not numeric: data row 21 holds 'fast'",
    ),
    "too-few-rows": (
        lambda d: ["audit", str(_write(d / "f.csv", _rows(9)))],
        "has 9 complete rows",
    ),
    "nan-and-inf": (
        lambda d: ["audit", str(_write(d / "n.csv", _rows(20) + "nan,0.1\ninf,0.2\n0.3,\n"))],
        "3 of 23 rows have missing or invalid values",
    ),
    "weights-length": (
        lambda d: ["audit", str(_write(d / "w.csv", _rows(20))), "--weights", "1,2,3"],
        "has 3 weights for 2 modules",
    ),
    "constant-column": (
        lambda d: ["audit", str(_write(d / "k.csv", _rows(20, lambda i: f"{i},1.5")))],
        "column 'e_v' is constant",
    ),
    "horizon-and-weights": (
        lambda d: ["audit", "x.csv", "--horizon", "3", "--weights", "1,3"],
        "either --horizon",
    ),
    "three-modules-no-weights": (
        lambda d: ["audit", "x.csv", "--errors", "a,b,c"],
        "3 modules need --weights",
    ),
    "sigmas-count": (lambda d: ["audit", "x.csv", "--sigmas", "s"], "1 entry for 2 modules"),
    "bad-sigma-entry": (
        lambda d: ["audit", str(_write(d / "s.csv", _rows(20))), "--sigmas", "sp,fit"],
        "'sp' is not a column",
    ),
    "bad-level": (lambda d: ["audit", "x.csv", "--levels", "0.5,1.2"], "--levels"),
    "example-with-file": (
        lambda d: ["audit", "x.csv", "--example", str(d / "e.csv")],
        "without FILE",
    ),
    "no-file": (lambda d: ["audit"], "audit needs FILE"),
    "negative-bootstrap": (lambda d: ["audit", "x.csv", "--bootstrap", "-1"], "--bootstrap"),
    "out-holds-the-log": (
        lambda d: ["audit", str(_write(d / "o.csv", _rows(20))), "--out", str(d)],
        "holds FILE",
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_cli_bad_input_is_one_clear_line(case, tmp_path, cli_here):
    """Exit 2, one line `composim: error: ...` naming the problem, no traceback (in this
    process; tests/test_reliability.py runs bad input in real processes)."""
    make_args, expected = BAD_INPUT[case]
    status, stdout, err = cli_here(*make_args(tmp_path))
    assert status == 2, err
    assert err.startswith("composim: error: ") and err.count("\n") == 1, err
    for message in (expected,) if isinstance(expected, str) else expected:
        assert message in err, err
    assert "Traceback" not in err and stdout == ""


def test_drop_missing_drops_and_says_so(tmp_path):
    path = _write(tmp_path / "n.csv", _rows(40) + "nan,0.1\ninf,0.2\n0.3,\n")
    before = sha256(path)
    cfg = audit.audit_config(file=str(path), drop_missing=True, bootstrap="50")
    log = audit.load_log(cfg)
    document = audit.audit_document(cfg, log, audit.run_audit(cfg, log))
    assert document["input"]["rows_dropped"] == 3 and document["rows"][0]["n"] == 40
    assert any("dropped 3 of 43 rows" in w for w in document["warnings"])
    assert sha256(path) == before


def test_small_groups_draw_their_figures(cli_here, tmp_path):
    """Groups of 60 rows (coverage 1 at some levels, so an interval ends at or just below its
    point) still draw every figure: the error bars end at the point instead of failing."""
    rng = np.random.default_rng(3)
    lines = ["e_p,e_v,regime"]
    for g in range(5):
        for a, b in rng.standard_normal((60, 2)):
            lines.append(f"{0.3 * a},{0.2 * (0.5 * a + 0.8 * b)},g{g}")
    log = tmp_path / "small.csv"
    log.write_text("\n".join(lines) + "\n")
    status, _, err = cli_here(
        "audit", str(log), "--group-by", "regime", "--out", str(tmp_path / "run")
    )
    assert status == 0, err
    assert len(list((tmp_path / "run").glob("*.png"))) == 3


def test_error_bars_never_negative():
    from viz.figures.audit import error_bars

    below, above = error_bars([1.0, 0.5], [0.97, 0.6], [0.9999999999999999, 0.7])
    assert below.tolist() == pytest.approx([0.03, 0.0])
    assert above.tolist() == pytest.approx([0.0, 0.2])
