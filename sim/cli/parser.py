"""The `composim` argument parser: a subcommand per registered experiment, then the rest.

Each experiment's subcommand is built from its registry entry (`sim.experiments.registry`):
its option table, then its other arguments.
"""

from __future__ import annotations

import argparse

from sim.errors import UsageError
from sim.experiments.parameters import SEED
from sim.experiments.registry import EXPERIMENTS, Argument, output_arguments
from sim.options import OptionTable


class Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, no usage dump
        raise UsageError(message)


def add_options(p: argparse.ArgumentParser, table: OptionTable) -> None:
    """One `--key` per option of the table, with its default and help."""
    for o in table:
        p.add_argument(
            o.flag, dest=o.key, default=o.default, help=f"{o.help_text} (default {o.default})"
        )


def add_arguments(p: argparse.ArgumentParser, arguments: tuple[Argument, ...]) -> None:
    """The arguments of a command beyond its option table, in order."""
    for a in arguments:
        if a.switch:
            p.add_argument(a.flag, action="store_true", help=a.help)
        elif a.default is not None:
            p.add_argument(a.flag, default=a.default, help=a.help)
        else:
            p.add_argument(a.flag, help=a.help)


def _experiments(sub) -> None:
    """One subcommand per registered experiment, in registry order."""
    for experiment in EXPERIMENTS.values():
        p = sub.add_parser(experiment.name, help=experiment.help)
        add_options(p, experiment.options)
        add_arguments(p, experiment.arguments)


def _paper(sub) -> None:
    p = sub.add_parser("paper", help="everything the paper reports, into --out (run directory)")
    p.add_argument("--out", default="runs/paper", help="run directory (default runs/paper)")
    p.add_argument("--quick", action="store_true", help="10x fewer samples, trials and reps")
    p.add_argument("--force", action="store_true", help="replace an existing run directory")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--seed", default=SEED.default, help=f"root seed (default {SEED.default})")
    p.add_argument(
        "--workers", default="2", help="worker processes; results do not depend on it (default 2)"
    )


def _check(sub) -> None:
    p = sub.add_parser(
        "check", help="compare a paper run's results files with the pinned reference numbers"
    )
    p.add_argument(
        "run", nargs="?", default="runs/paper", help="run directory (default runs/paper)"
    )
    p.add_argument(
        "--reference",
        help="reference directory (default: runs/reference/paper, or .../quick for a quick run)",
    )


def _sweep(sub) -> None:
    p = sub.add_parser("sweep", help="a parameter sweep from a sweep file (runs/*.toml)")
    p.add_argument("file", help="sweep file: experiment, [params], [grid], [[zip]]")
    p.add_argument(
        "--executor", default="serial", help="serial | processes | dask (default serial)"
    )
    p.add_argument("--scheduler", help="address of a running Dask scheduler, tcp://HOST:PORT")
    p.add_argument("--workers", help="worker processes (default: the usable cores)")
    p.add_argument("--out", help="run directory (default: FILE without .toml, plus -sweep)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run in --out")
    p.add_argument("--force", action="store_true", help="replace an existing run directory")
    p.add_argument(
        "--chunk-trials", help="closed-loop trials per task (default 32768, or the run's)"
    )
    p.add_argument("--no-trials", action="store_true", help="write no per-trial Parquet parts")
    p.add_argument(
        "--max-points", help="largest grid accepted (default 100000; the grid is counted first)"
    )
    p.add_argument("--format", default="table", help="table | json | csv (default table)")


def _audit(sub) -> None:
    p = sub.add_parser("audit", help="audit a residual log: does marginal calibration compose?")
    p.add_argument("file", nargs="?", metavar="FILE", help="CSV or Parquet log, a row per sample")
    p.add_argument("--errors", help="error columns (estimate - truth) (default e_p,e_v)")
    p.add_argument("--estimate", help="estimate columns, one per module (with --truth)")
    p.add_argument("--truth", help="truth columns, paired with --estimate")
    p.add_argument(
        "--sigmas",
        help="per module: a column of reported sigmas, a number, or fit; 'fit' alone fits "
        "every module (the default)",
    )
    p.add_argument("--horizon", help="two modules: horizons h [s] of e1 + h e2 (default 3.0)")
    p.add_argument(
        "--weights", action="append", help="weights W,W,... of sum w_i e_i; more: ';' or repeat"
    )
    p.add_argument("--group-by", help="audit each value of this column apart (regimes)")
    p.add_argument(
        "--levels",
        default="0.5,0.8,0.9,0.95",
        help="nominal coverage levels (default 0.5,0.8,0.9,0.95)",
    )
    p.add_argument("--tolerance", default="0.02", help="coverage tolerance (default 0.02)")
    p.add_argument("--bootstrap", default="1000", help="bootstrap resamples (default 1000, 0: off)")
    p.add_argument("--drop-missing", action="store_true", help="drop rows with invalid values")
    p.add_argument("--example", metavar="PATH", help="write a synthetic example log and exit")
    p.add_argument("--seed", default=SEED.default, help=f"root seed (default {SEED.default})")
    add_arguments(p, output_arguments())


def _plugins(sub) -> None:
    p = sub.add_parser(
        "plugins", help="the installed plug-ins (interfaces, planners, scenes), where each is from"
    )
    p.add_argument("--format", default="table", help="table | json (default table)")


def build_parser(description: str, version: str) -> Parser:
    """The parser of every command; each subparser's `command` names it."""
    parser = Parser(prog="composim", description=description)
    parser.add_argument("--version", action="version", version=f"composim {version}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    _experiments(sub)
    _paper(sub)
    _check(sub)
    _sweep(sub)
    _audit(sub)
    _plugins(sub)
    return parser
