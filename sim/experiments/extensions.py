"""Studies beyond the paper: non-Gaussian dependence, conformal calibration, coverage maps,
the budget interface's guarantee, and errors correlated in time.

Each study returns plain rows; `composim paper` writes them in an extensions section of its
output, separate from the reproduction.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.special import betaincinv

from estimators import MarginalReport
from estimators.interfaces import Evidence, make_interface
from estimators.laws import GaussianErrorLaw
from estimators.predictions import conformal_rank
from sim.experiments import parameters as p
from sim.experiments.closedloop import ClosedLoopConfig, closedloop_rows, run_closedloop
from sim.experiments.openloop import OpenLoopConfig, run_openloop
from sim.stats import metrics

EXTENSIONS_DIR = "extensions"  # the run directory's subfolder for these studies
MARGINALS = ("gaussian", "laplace", "t:5", "uniform")
COPULAS = ("gaussian", "t:4", "clayton", "gumbel", "frank")
BUDGET_BOUNDS = (0.0, 0.3, 0.6, 0.9, 1.0)


@dataclass(frozen=True)
class ExtensionsConfig:
    """Parameters of the extension studies (the paper's model unless said otherwise)."""

    seed: int = p.SEED.value
    sigma_p: float = p.SIGMA_P.value  # [m]
    sigma_v: float = p.SIGMA_V.value  # [m/s]
    horizon: float = 3.0  # [s]
    dependence_rho: float = 0.6  # reachable by every copula listed, both tails
    dependence_samples: int = 100_000
    n_cal: int = p.N_CAL.value  # calibration samples of the empirical and conformal
    dependence_interfaces: tuple[str, ...] = ("independence", "oracle", "empirical", "conformal")
    levels: tuple[str, ...] = ("0.5", "0.8", "0.95")
    map_horizons: tuple[float, ...] = tuple(np.round(np.linspace(-4.0, 4.0, 33), 2).tolist())
    map_rho: tuple[float, ...] = tuple(np.round(np.linspace(-1.0, 1.0, 41), 2).tolist())
    temporal_phi: tuple[float, ...] = (0.0, 0.5, 0.9)
    temporal_rho: tuple[float, ...] = (-0.9, 0.9)
    closedloop_interfaces: tuple[str, ...] = (
        "independence",
        "empirical",
        "oracle",
        "robust",
        "conformal",
    )
    trials: int = 30_000

    def quick(self) -> ExtensionsConfig:
        """A tenth of the samples and trials."""
        return replace(
            self, dependence_samples=self.dependence_samples // 10, trials=self.trials // 10
        )


def dependence_study(config: ExtensionsConfig) -> list[dict]:
    """Open-loop coverage for every marginal x copula at one rho: Gaussian interfaces that
    know the true variance still miss when the composed error is not Gaussian; the
    distribution-free conformal interface does not."""
    return [
        row
        for marginals in MARGINALS
        for dependence in COPULAS
        for row in dependence_cell(config, marginals, dependence)
    ]


def dependence_cell(config: ExtensionsConfig, marginals: str, dependence: str) -> list[dict]:
    """The dependence study's rows of one marginal x copula (each cell stands alone)."""
    ol = OpenLoopConfig(
        rho=(config.dependence_rho,),
        interfaces=config.dependence_interfaces,
        sigma_p=config.sigma_p,
        sigma_v=config.sigma_v,
        horizon=(config.horizon,),
        samples=config.dependence_samples,
        levels=config.levels,
        n_cal=config.n_cal,
        seed=config.seed,
        marginals=marginals,
        dependence=dependence,
    )
    rows = []
    for row in run_openloop(ol):
        n = config.dependence_samples
        rows.append(
            {
                "marginals": marginals,
                "dependence": dependence,
                "rho": row["rho"],
                "achieved_rho": row["achieved_rho"],
                "interface": row["interface"],
                "component_coverage": row["component_coverage"],
                "coverage": row["coverage"],
                "coverage_se": {lv: metrics.binomial_se(float(lv), n) for lv in config.levels},
                "brier": row["brier"],
                "ece": row["ece"],
                "conformal_band": (
                    {lv: conformal_band(float(lv), config.n_cal) for lv in config.levels}
                    if row["interface"] == "conformal"
                    else None
                ),
            }
        )
    return rows


def conformal_band(level: float, n_cal: int, mass: float = 0.95) -> list[float]:
    """Central `mass` interval of split-conformal coverage given one calibration set.

    With k = ceil((n + 1) level), the coverage conditional on the calibration set is
    Beta(k, n + 1 - k) for continuous scores (Vovk 2012), so this band, not the test-sample
    error alone, says whether a single run's coverage is consistent with the guarantee.
    """
    k = conformal_rank(n_cal, level)
    tail = 0.5 * (1.0 - mass)
    return [float(betaincinv(k, n_cal + 1 - k, q)) for q in (tail, 1.0 - tail)]


def coverage_map(config: ExtensionsConfig, level: float = 0.95) -> list[dict]:
    """Analytic coverage (paper Eq. 5) of each Gaussian interface over horizon x rho.

    Independence turns from conservative to overconfident with the sign of h rho; the
    budget interface is conservative exactly where h rho <= |h| RB.
    """
    reports = MarginalReport(config.sigma_p, config.sigma_v)
    names = ("independence", "robust", *(f"budget:{b:g}" for b in BUDGET_BOUNDS[1:-1]))
    h = np.asarray(config.map_horizons, dtype=float)
    rows = []
    for rho in config.map_rho:
        law = GaussianErrorLaw(config.sigma_p, config.sigma_v, rho)
        s_true = np.sqrt(law.composed_variance(h))
        for name in names:
            s_i = np.sqrt(make_interface(name, reports, Evidence()).composed_variance(h))
            cov = metrics.analytic_coverage(s_i, s_true, level)
            rows.extend(
                {"interface": name, "rho": rho, "horizon": float(hk), "coverage": float(c)}
                for hk, c in zip(h, cov, strict=True)
            )
    return rows


def budget_guarantee(config: ExtensionsConfig, level: float = 0.95) -> list[dict]:
    """Coverage of budget:RB against the true rho at the paper's horizon, with the check
    that it is at least nominal exactly when the declared bound covers rho (h rho <= |h| RB)."""
    reports = MarginalReport(config.sigma_p, config.sigma_v)
    h = config.horizon
    rows = []
    for bound in BUDGET_BOUNDS:
        interface = make_interface(f"budget:{bound:g}", reports, Evidence())
        s_i = float(np.sqrt(interface.composed_variance(h)))
        for rho in config.map_rho:
            law = GaussianErrorLaw(config.sigma_p, config.sigma_v, rho)
            s_true = float(np.sqrt(law.composed_variance(h)))
            cov = float(metrics.analytic_coverage(s_i, s_true, level))
            covered = h * rho <= abs(h) * bound
            rows.append(
                {
                    "bound": bound,
                    "rho": rho,
                    "coverage": cov,
                    "bound_covers_rho": bool(covered),
                    "at_least_nominal": bool(cov >= level - 1e-12),
                }
            )
    return rows


def temporal_study(config: ExtensionsConfig) -> list[dict]:
    """Closed loop with errors correlated in time (AR(1) with coefficient phi)."""
    rows = []
    for phi in config.temporal_phi:
        cl = ClosedLoopConfig(
            rho=config.temporal_rho,
            interfaces=config.closedloop_interfaces,
            trials=config.trials,
            seed=config.seed,
            sigma_p=config.sigma_p,
            sigma_v=config.sigma_v,
            temporal_phi=phi,
        )
        rows.extend({"temporal_phi": phi, **row} for row in closedloop_rows(cl, run_closedloop(cl)))
    return rows


def extension_maps(config: ExtensionsConfig) -> dict[str, list[dict]]:
    """The closed-form studies: coverage maps and the budget guarantee."""
    return {"coverage_map": coverage_map(config), "budget_guarantee": budget_guarantee(config)}


def run_extensions(config: ExtensionsConfig) -> dict[str, list[dict]]:
    """Every extension study, keyed by the name of its table."""
    return {
        "dependence": dependence_study(config),
        "coverage_map": coverage_map(config),
        "budget_guarantee": budget_guarantee(config),
        "temporal": temporal_study(config),
    }
