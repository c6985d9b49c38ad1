"""The difference test of one paper number against our estimates, and its record.

Both the paper's number and ours are Monte Carlo estimates of the same quantity, so a
verdict counts both runs' errors, plus half a unit of the paper's last printed digit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Z95 = 1.959963984540054  # two-sided 95% normal quantile


@dataclass(frozen=True)
class Estimate:
    """One of our numbers in the paper's unit, with its Monte Carlo standard error.

    Attributes:
        label: Where it comes from, e.g. "ρ = +0.9, oracle".
        value: Our value [paper's unit].
        se: Our Monte Carlo standard error [paper's unit]; 0 for a closed form.
        kind: "proportion" (binomial, pooled test), "mean" (any other estimate) or "exact".
        n: Our sample size behind it (samples, trials or repetitions).
        scale: Paper's unit per fraction (100 for percent, 1e4 per 10k, else 1).
    """

    label: str
    value: float
    se: float
    kind: str
    n: int = 0
    scale: float = 1.0


@dataclass(frozen=True)
class Verdict:
    """A difference test of one paper number against one of ours.

    Attributes:
        agrees: Whether the paper's number is within the test's tolerance of ours.
        difference: Ours minus the paper's [paper's unit].
        se_difference: Standard error of the difference (both runs' Monte Carlo error).
        tolerance: 1.96 se_difference plus half a unit of the paper's last printed digit.
        z: |difference| / se_difference (inf for a closed form that differs).
    """

    agrees: bool
    difference: float
    se_difference: float
    tolerance: float
    z: float


def difference_se(estimate: Estimate, paper_value: float, n_paper: int | None) -> float:
    """Standard error of (ours - paper) when both are Monte Carlo estimates of one quantity.

    Proportions use the pooled two-sample binomial error sqrt(p (1 - p) (1/n + 1/n_paper));
    other estimates sqrt(se^2 + se_paper^2), the paper's error taken as ours scaled to its
    sample size: se sqrt(1 + n / n_paper) (sqrt(2) se at equal sizes).
    """
    if estimate.kind == "exact":
        return 0.0
    n_p = n_paper or estimate.n
    if estimate.kind == "proportion":
        p_ours = estimate.value / estimate.scale
        p_paper = min(max(paper_value / estimate.scale, 0.0), 1.0)
        pooled = (p_ours * estimate.n + p_paper * n_p) / (estimate.n + n_p)
        return estimate.scale * math.sqrt(
            max(pooled * (1.0 - pooled), 0.0) * (1.0 / estimate.n + 1.0 / n_p)
        )
    return estimate.se * math.sqrt(1.0 + estimate.n / n_p) if estimate.n else estimate.se * 2**0.5


def verdict(
    paper_value: float,
    half_unit: float,
    estimate: Estimate,
    relation: str = "eq",
    n_paper: int | None = None,
) -> Verdict:
    """Does the paper's number agree with ours? A two-sided 95% difference test.

    Agrees when |ours - paper| <= 1.96 SE(ours - paper) + half a unit of the paper's last
    printed digit. For a bound claim ("le": the paper's quantity is at most its value, "ge":
    at least), ours agrees when it does not exceed the bound by more than that tolerance.
    """
    se = difference_se(estimate, paper_value, n_paper)
    diff = estimate.value - paper_value
    tol = Z95 * se + half_unit + 1e-9 * max(1.0, abs(paper_value))
    if relation == "le":
        agrees = diff <= tol
    elif relation == "ge":
        agrees = -diff <= tol
    else:
        agrees = abs(diff) <= tol
    z = abs(diff) / se if se > 0 else (0.0 if abs(diff) <= tol else math.inf)
    return Verdict(bool(agrees), diff, se, tol, z)


def decimals_of(printed: str) -> int:
    """How many decimals the paper printed: "86.47" -> 2, "over 92\\%" -> 0."""
    digits = "".join(c for c in printed if c.isdigit() or c == ".")
    return len(digits.split(".", 1)[1]) if "." in digits else 0


def half_unit_of(printed: str) -> float:
    """Half a unit of the last printed digit: "86.47" -> 0.005, "100\\%" -> 0.5."""
    return 0.5 * 10.0 ** -decimals_of(printed)


@dataclass
class Comparison:
    """One paper number beside ours.

    Attributes:
        source: "Table I" or the claim's id.
        where: The setting, e.g. "ρ = +0.9, oracle, α = 0.05" (or the claim's scope).
        quantity: The quantity's key, e.g. "future_coverage".
        printed: The number as the paper prints it, e.g. "86.47".
        paper: The paper's value [paper's unit].
        relation: "eq", "approx", "le" (at most) or "ge" (at least).
        suite: The paper's suite, e.g. "open_loop" or "closed_loop_sensitivity".
        spec: The Table I row or claim it comes from.
        estimates: Ours, one per setting the paper's number covers (none if not computed).
        verdicts: One difference test per estimate.
        reason: Why it differs (empty when it agrees).
        category: The reason's category (see `sim.report.explanations.explain`).
        rendered: False for a claim of the .tex that does not appear in the PDF.
        line: The paper's source line, if known.
    """

    source: str
    where: str
    quantity: str
    printed: str
    paper: float
    relation: str
    suite: str
    spec: dict
    estimates: list[Estimate]
    verdicts: list[Verdict]
    reason: str = ""
    category: str = ""
    rendered: bool = True
    line: int | None = None

    @property
    def agrees(self) -> bool:
        return all(v.agrees for v in self.verdicts)

    @property
    def worst(self) -> int:
        """The index of the estimate furthest from the paper (a disagreement first)."""

        def key(i):
            v = self.verdicts[i]
            return (not v.agrees, v.z if math.isfinite(v.z) else 1e300)

        return max(range(len(self.verdicts)), key=key)
