"""Rendering a paper run: its tables, and its comparison with the paper's numbers.

`render_tables` turns a results document (what `sim.experiments.paper` saves as
results.json) into table1, sensitivity and calibration as Markdown and CSV; it takes no
paper numbers, so the tables hold our results only. `render_comparison` sets every number
the paper states beside ours, with our 95% Monte Carlo interval and a verdict computed by
a difference test; the paper's numbers are only ever compared against, never used to
compute or adjust a result.

Modules, one job each:

- `numbers`: opens the paper's numbers (the only module that does).
- `display`: how names and values are written (interfaces, ρ, ±, percent).
- `results`: look-ups into a results document.
- `tables`: table1, sensitivity and calibration, Markdown and CSV.
- `verdicts`: the difference test of one paper number against ours.
- `comparison`: every paper number beside our estimate of it.
- `explanations`: the reason a paper number differs from ours.
- `claims`: the qualitative claims, one named rule each.
- `render`: report.md and summary.md.
- `extensions`: the extension studies' CSV files and README.md.
"""

from sim.report.claims import check_qualitative
from sim.report.comparison import TABLE1_QUANTITIES, compare_all
from sim.report.extensions import render_extension_tables
from sim.report.numbers import load_paper_numbers
from sim.report.render import render_comparison, render_report, render_run_directory
from sim.report.tables import SENSITIVITY_KEYS, render_table1_md, render_tables, table1_rows
from sim.report.verdicts import Estimate, half_unit_of, verdict

__all__ = [
    "SENSITIVITY_KEYS",
    "TABLE1_QUANTITIES",
    "Estimate",
    "check_qualitative",
    "compare_all",
    "half_unit_of",
    "load_paper_numbers",
    "render_comparison",
    "render_extension_tables",
    "render_report",
    "render_run_directory",
    "render_table1_md",
    "render_tables",
    "table1_rows",
    "verdict",
]
