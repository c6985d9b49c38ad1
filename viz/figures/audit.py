"""Figures of `composim audit`, drawn from the audit's rows and group details alone.

- `audit_scatter[_A_B].png`: the module errors of each pair, per group, with the fitted 95%
  ellipse (the log's sample covariance) and the 95% ellipse independence assumes;
- `audit_coverage_levels.png`: coverage against the nominal level, per interface, per group
  and composition;
- `audit_coverage_horizon.png`: coverage at the target level against the horizon (or the
  weight vector), per interface, per group.

The figures read what sim.audit computed; they decide nothing. They are drawn on
matplotlib's Agg canvas directly (no pyplot, no global backend state).
"""

from __future__ import annotations

import itertools
import re

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from sim.audit.text import shown
from viz.figures import png
from viz.figures.paper import RC, interface_style

DPI = 130  # [dots per inch]
PANEL = (3.3, 2.7)  # size of one panel [in]
MAX_GROUPS = 6  # panels per row: the pooled log and up to 5 groups
MAX_COMPOSITIONS = 4  # rows of the coverage-against-level figure
MAX_PAIRS = 6  # scatter figures for k modules
CHI2_2_95 = 5.991464547107979  # chi-square quantile, 2 dof, 0.95: the 95% ellipse

# The interfaces' styles are the figures' (viz.figures.paper), with the audit's own labels.
AUDIT_LABELS = {
    "independence": "independence",
    "oracle": "oracle (log covariance)",
    "robust": "robust",
    "budget": "budget",
    "conformal": "conformal (held out)",
}
STYLES = {
    name: (
        interface_style(name).color,
        interface_style(name).marker,
        interface_style(name).linestyle,
        label,
    )
    for name, label in AUDIT_LABELS.items()
}


def error_bars(y, lo, hi) -> list[np.ndarray]:
    """Matplotlib's (below, above) error-bar lengths of intervals [lo, hi] around y.

    An interval need not contain its point (a percentile bootstrap interval, or a Wilson
    bound that rounds just below a coverage of 1): the bar then ends at the point.
    """
    y = np.asarray(y, dtype=float)
    return [np.maximum(y - np.asarray(lo), 0.0), np.maximum(np.asarray(hi) - y, 0.0)]


def _new_figure(cols: int, rows: int) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(PANEL[0] * cols, PANEL[1] * rows + 0.55), layout="constrained")
    FigureCanvasAgg(fig)
    axes = np.atleast_2d(fig.subplots(rows, cols, squeeze=False))
    return fig, axes


def _png(fig: Figure) -> bytes:
    return png.to_png(fig, DPI)


def figure_text(text) -> str:
    """Text from the log (a group label, a column name) as a figure shows it: control
    characters escaped (`shown`) and '$' literal, never the start of a formula."""
    return shown(text).replace("$", r"\$")


def _group_name(label) -> str:
    return "all rows" if label is None else str(label)


def _where(group_by, label) -> str:
    """'all rows' or 'GROUP_BY = label', escaped for a title."""
    return _group_name(label) if label is None else figure_text(f"{group_by} = {label}")


def ellipse(covariance: np.ndarray, points: int = 200) -> np.ndarray:
    """The 95% probability ellipse of a zero-mean 2D Gaussian, shape (points, 2)."""
    values, vectors = np.linalg.eigh(np.asarray(covariance, dtype=float))
    radii = np.sqrt(np.maximum(values, 0.0) * CHI2_2_95)
    t = np.linspace(0.0, 2.0 * np.pi, points)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    return (circle * radii) @ vectors.T


def _shared_legend(fig: Figure, handles, ncol: int) -> None:
    fig.legend(handles=handles, loc="outside upper center", ncol=ncol)


def scatter_figure(details, modules, pair: tuple[int, int], group_by: str | None) -> Figure:
    """Errors of one module pair per group with the fitted and the independence ellipses."""
    i, j = pair
    shown = details[:MAX_GROUPS]
    with matplotlib.rc_context(RC):
        fig, axes = _new_figure(len(shown), 1)
        for ax, d in zip(axes[0], shown, strict=True):
            xy = d.errors_sample[:, [i, j]]
            cov = d.error_covariance[np.ix_([i, j], [i, j])]
            independent = np.diag(d.independence_sd[[i, j]] ** 2)
            fitted_ring, indep_ring = ellipse(cov), ellipse(independent)
            ax.scatter(xy[:, 0], xy[:, 1], s=3, color="#7A7A7A", alpha=0.35, linewidths=0)
            ax.plot(fitted_ring[:, 0], fitted_ring[:, 1], color="#000000", lw=1.6)
            ax.plot(
                indep_ring[:, 0],
                indep_ring[:, 1],
                color=STYLES["independence"][0],
                lw=1.6,
                linestyle=(0, (4, 2)),
            )
            rho = cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1])
            ax.set_title(f"{_where(group_by, d.label)} (n = {d.n})")
            ax.text(
                0.03,
                0.97,
                f"ρ = {rho:+.2f}",
                transform=ax.transAxes,
                va="top",
                ha="left",
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1.5},
            )
            unit = " / sigma (standardised)" if d.standardised else " error"
            ax.set_xlabel(f"{figure_text(modules[i])}{unit}")
            ax.set_ylabel(f"{figure_text(modules[j])}{unit}")
            reach = np.vstack([fitted_ring, indep_ring])
            lim_x = 1.15 * np.max(np.abs(reach[:, 0]))
            lim_y = 1.15 * np.max(np.abs(reach[:, 1]))
            ax.set_xlim(-lim_x, lim_x)
            ax.set_ylim(-lim_y, lim_y)
            ax.axhline(0.0, color="#BBBBBB", lw=0.6, zorder=0)
            ax.axvline(0.0, color="#BBBBBB", lw=0.6, zorder=0)
        handles = [
            Line2D([], [], color="#000000", lw=1.6, label="95% ellipse, sample covariance"),
            Line2D(
                [],
                [],
                color=STYLES["independence"][0],
                lw=1.6,
                linestyle=(0, (4, 2)),
                label="95% ellipse independence assumes",
            ),
            Line2D([], [], color="#7A7A7A", marker="o", lw=0, markersize=3, label="logged errors"),
        ]
        _shared_legend(fig, handles, 3)
    return fig


def _interface_handles(names, lines: bool = True) -> list:
    handles = []
    for name in names:
        color, marker, dash, label = STYLES[name]
        handles.append(
            Line2D(
                [], [], color=color, marker=marker, linestyle=dash if lines else "none", label=label
            )
        )
    return handles


def coverage_levels_figure(document: dict) -> Figure:
    """Coverage against nominal level per interface (rows: compositions, columns: groups)."""
    config = document["config"]
    rows = document["rows"]
    levels = config["levels"]
    x = np.array([float(v) for v in levels])
    groups = list(dict.fromkeys(r["group"] for r in rows))[:MAX_GROUPS]
    comps = list(dict.fromkeys(_comp_key(r) for r in rows))[:MAX_COMPOSITIONS]
    names = list(STYLES)
    with matplotlib.rc_context(RC):
        fig, axes = _new_figure(len(groups), len(comps))
        offsets = np.linspace(-0.006, 0.006, len(names))
        for (ci, comp), (gi, group) in itertools.product(enumerate(comps), enumerate(groups)):
            ax = axes[ci, gi]
            row = next(r for r in rows if r["group"] == group and _comp_key(r) == comp)
            ax.plot([0.45, 1.0], [0.45, 1.0], color="#999999", lw=0.8, zorder=0)
            for name, dx in zip(names, offsets, strict=True):
                color, marker, dash, _ = STYLES[name]
                y = np.array([row["coverage"][name][lv] for lv in levels])
                cis = [row["coverage_ci"][name][lv] for lv in levels]
                ax.plot(x + dx, y, color=color, marker=marker, linestyle=dash, lw=1.0)
                if all(c is not None for c in cis):
                    lo = np.array([c[0] for c in cis])
                    hi = np.array([c[1] for c in cis])
                    ax.errorbar(
                        x + dx,
                        y,
                        yerr=error_bars(y, lo, hi),
                        fmt="none",
                        ecolor=color,
                        elinewidth=0.9,
                    )
            ax.set_title(f"{_where(config['group_by'], group)}, {_comp_label(row)}")
            ax.set_xlabel("nominal level")
            ax.set_ylabel("coverage")
            lo_all = min(
                min(row["coverage"][n][lv] for n in names for lv in levels), float(x.min())
            )
            ax.set_xlim(float(x.min()) - 0.04, min(1.0, float(x.max()) + 0.04))
            ax.set_ylim(max(0.0, lo_all - 0.04), 1.005)
        _shared_legend(fig, _interface_handles(names), len(names))
    return fig


def _comp_key(row: dict):
    return row["horizon"] if row["horizon"] is not None else tuple(row["weights"])


def _comp_label(row: dict) -> str:
    if row["horizon"] is not None:
        return f"h = {row['horizon']:g} s"
    return "w = (" + ", ".join(f"{w:g}" for w in row["weights"]) + ")"


def coverage_horizon_figure(document: dict, details) -> Figure:
    """Coverage at the target level against the horizon (or weight vector), per group."""
    config = document["config"]
    rows = document["rows"]
    level = _target(config)
    c = float(level)
    horizon_mode = config["horizon"] is not None
    shown = details[:MAX_GROUPS]
    with matplotlib.rc_context(RC):
        fig, axes = _new_figure(len(shown), 1)
        for ax, d in zip(axes[0], shown, strict=True):
            group_rows = [r for r in rows if r["group"] == d.label]
            if horizon_mode:
                xs = np.array([r["horizon"] for r in group_rows])
            else:
                xs = np.arange(len(group_rows), dtype=float)
            ax.axhline(c, color="#999999", lw=0.8, zorder=0)
            lowest = c
            if d.curve is not None:
                for name, values in d.curve["coverage"].items():
                    color, _, dash, _ = STYLES[name]
                    ax.plot(d.curve["horizon"], values, color=color, linestyle=dash, lw=1.2)
                    lowest = min(lowest, float(np.min(values)))
            span = float(np.ptp(xs)) if horizon_mode and len(xs) > 1 else 1.0
            if horizon_mode and d.curve is not None:
                span = float(np.ptp(d.curve["horizon"]))
            offsets = np.linspace(-0.1, 0.1, len(STYLES)) * (0.15 * span if horizon_mode else 1)
            for name, dx in zip(STYLES, offsets, strict=True):
                color, marker, _, _ = STYLES[name]
                y = np.array([r["coverage"][name][level] for r in group_rows])
                cis = [r["coverage_ci"][name][level] for r in group_rows]
                lowest = min(lowest, float(y.min()))
                yerr = None
                if all(ci is not None for ci in cis):
                    yerr = error_bars(y, [ci[0] for ci in cis], [ci[1] for ci in cis])
                ax.errorbar(
                    xs + dx,
                    y,
                    yerr=yerr,
                    color=color,
                    marker=marker,
                    linestyle="none",
                    elinewidth=0.9,
                )
            on_log = np.array([r["empirical_coverage"]["independence"][level] for r in group_rows])
            ax.plot(
                xs + offsets[list(STYLES).index("independence")],
                on_log,
                linestyle="none",
                marker="o",
                markersize=7,
                markerfacecolor="none",
                markeredgecolor=STYLES["independence"][0],
            )
            lowest = min(lowest, float(on_log.min()))
            ax.set_title(f"{_where(config['group_by'], d.label)} (n = {d.n})")
            ax.set_ylabel(f"coverage at nominal {100 * c:g}%")
            if horizon_mode:
                ax.set_xlabel("horizon h [s]")
            else:
                ax.set_xticks(xs, [_comp_label(r)[4:] for r in group_rows], rotation=20)
                ax.set_xlabel("weight vector w")
            ax.set_ylim(max(0.0, lowest - 0.03), 1.005)
        handles = _interface_handles(STYLES, lines=horizon_mode)
        handles.append(
            Line2D(
                [],
                [],
                linestyle="none",
                marker="o",
                markersize=7,
                markerfacecolor="none",
                markeredgecolor=STYLES["independence"][0],
                label="independence on the log",
            )
        )
        _shared_legend(fig, handles, 3)
    return fig


def _target(config: dict) -> str:
    values = [float(x) for x in config["levels"]]
    if 0.95 in values:
        return config["levels"][values.index(0.95)]
    return config["levels"][int(np.argmax(values))]


def audit_figures(result, document: dict) -> dict[str, bytes]:
    """Every audit figure as PNG bytes, keyed by file name."""
    modules = document["config"]["modules"]
    group_by = document["config"]["group_by"]
    pairs = list(itertools.combinations(range(len(modules)), 2))[:MAX_PAIRS]
    out = {}
    for i, j in pairs:
        tag = "_".join(re.sub(r"[^A-Za-z0-9.-]+", "-", modules[m]) for m in (i, j))
        name = "audit_scatter.png" if len(modules) == 2 else f"audit_scatter_{tag}.png"
        out[name] = _png(scatter_figure(result.details, modules, (i, j), group_by))
    out["audit_coverage_levels.png"] = _png(coverage_levels_figure(document))
    out["audit_coverage_horizon.png"] = _png(coverage_horizon_figure(document, result.details))
    return out


def write_audit_figures(run, result, document: dict) -> list[str]:
    """Write the audit figures into the run directory; returns their file names."""
    names = []
    for name, data in audit_figures(result, document).items():
        run.write_bytes(name, data)
        names.append(name)
    return names
