"""Look-ups into a paper run's results document by (suite, ρ, interface, α)."""

from __future__ import annotations

import math

from sim.stats.metrics import binomial_se


def same_value(a, b) -> bool:
    """Whether two numbers of a results document (ρ, α, a level) name the same setting."""
    return a is not None and b is not None and abs(float(a) - float(b)) < 1e-9


def level_key(levels, level: float) -> str:
    """The key of `levels` (a dict keyed by level as written, e.g. "0.95") for `level`."""
    return next(k for k in levels if same_value(float(k), level))


def discordant_se(contrast: dict) -> float:
    """Standard error of a paired collision-count difference (McNemar), in events.

    The count difference a - b of matched binary outcomes has standard error ~sqrt of the
    number of discordant trials, a + b - 2 n11; at least one, so that zero counts still
    get an error.
    """
    discordant = contrast["collisions"] + contrast["reference_collisions"]
    discordant -= 2 * contrast["both_collided"]
    return math.sqrt(max(discordant, 1))


class Results:
    """Look-ups into a results document by (suite, rho, interface, alpha).

    Attributes:
        doc: The results document (what `sim.experiments.paper` saves as results.json).
        quick: Whether it is a quick run (a tenth of the paper's samples and trials).
        config: The run's resolved configuration; `samples`, `trials`, `alpha`, `rho`,
            `interfaces`, `extensions` and `levels` are its most used entries.
    """

    def __init__(self, doc: dict) -> None:
        self.doc = doc
        self.quick = doc["protocol"] == "quick"
        cfg = doc["config"]
        self.config = cfg
        self.samples = cfg["samples"]
        self.trials = cfg["trials"]
        self.alpha = cfg["alpha"]
        self.rho = cfg["rho"]
        self.interfaces = cfg["interfaces"]
        self.extensions = cfg["extensions"]
        self.levels = cfg["levels"]

    def openloop(self, rho, interface) -> dict:
        return next(
            r
            for r in self.doc["openloop"]
            if same_value(r["rho"], rho) and r["interface"] == interface
        )

    def closed(self, suite, rho, interface, alpha=None) -> dict:
        return self._condition(suite, "rows", rho, interface, alpha)

    def contrast(self, suite, rho, interface, alpha=None) -> dict:
        return self._condition(suite, "contrasts", rho, interface, alpha)

    def _condition(self, suite, table, rho, interface, alpha) -> dict:
        """The closed-loop `table` ("rows" or "contrasts") entry of one condition."""
        alpha = self.alpha if alpha is None else alpha
        return next(
            r
            for r in self.doc[suite][table]
            if same_value(r["rho"], rho)
            and r["interface"] == interface
            and same_value(r["alpha"], alpha)
        )

    def calibration(self, rho, n_cal) -> dict:
        return next(
            r for r in self.doc["calibration"] if same_value(r["rho"], rho) and r["n_cal"] == n_cal
        )

    def components(self, rho) -> dict:
        return next(r for r in self.doc["components"] if same_value(r["rho"], rho))

    def analytic(self, rho) -> dict:
        return next(r for r in self.doc["analytic_coverage"] if same_value(r["rho"], rho))

    # values with their Monte Carlo standard errors

    def coverage(self, rho, interface, level=0.95) -> tuple[float, float]:
        row = self.openloop(rho, interface)
        p = row["coverage"][level_key(row["coverage"], level)]
        return p, binomial_se(p, row["samples"])

    def score(self, name, rho, interface) -> tuple[float, float]:
        row = self.openloop(rho, interface)
        return row[name], row[f"{name}_se"]

    def collisions(self, suite, rho, interface, alpha=None) -> tuple[float, float]:
        row = self.closed(suite, rho, interface, alpha)
        return row["collisions_per_10k"], row["collisions_per_10k_se"]

    def stops(self, suite, rho, interface, alpha=None) -> tuple[float, float]:
        row = self.closed(suite, rho, interface, alpha)
        return row["mean_stop_steps"], row["mean_stop_steps_se"]
