"""`composim audit`: does the marginal calibration of a user's modules compose?

A residual log holds one row per synchronised sample and one error column (estimate minus
truth) per module. The composed error is a linear map e_c = sum_i w_i e_i of the module
errors: the paper's e_p + h e_v for two modules at horizon h, any weight vector for k
modules. Per composition and per group of rows the audit reports each module's own
calibration, the dependence of the standardised errors, the coverage each uncertainty
interface would deliver for the composed error, the variance ratio true / independence and
a one-sentence recommendation.

Modules: `config` (options), `logs` (reading the log), `dependence`, `coverage` and
`analysis` (the audit and its methods), `recommendation`, `render` (document, table,
Markdown), `text` (numbers in sentences), `example` (the synthetic log). The general
statistics live in `sim.stats`.
"""

from sim.audit.analysis import AuditResult, run_audit
from sim.audit.config import AuditConfig, audit_config
from sim.audit.coverage import INTERFACE_NAMES, interface_variances
from sim.audit.example import EXAMPLE_REGIMES, write_example_log
from sim.audit.logs import AuditLog, file_inside, load_log
from sim.audit.render import audit_document, audit_markdown, audit_table
from sim.stats.bootstrap import bootstrap_covariances
from sim.stats.calibration import probability_within_tolerance, rows_needed
from sim.stats.intervals import (
    bartlett_sphericity,
    correlation_homogeneity,
    correlation_p_value,
    fisher_interval,
    holm,
    wilson_interval,
)

# the names sim.cli, viz, the tests and the benchmarks reach as `audit.X`
__all__ = [
    "EXAMPLE_REGIMES",
    "INTERFACE_NAMES",
    "AuditConfig",
    "AuditLog",
    "AuditResult",
    "audit_config",
    "audit_document",
    "audit_markdown",
    "audit_table",
    "bartlett_sphericity",
    "bootstrap_covariances",
    "correlation_homogeneity",
    "correlation_p_value",
    "file_inside",
    "fisher_interval",
    "holm",
    "interface_variances",
    "load_log",
    "probability_within_tolerance",
    "rows_needed",
    "run_audit",
    "wilson_interval",
    "write_example_log",
]
