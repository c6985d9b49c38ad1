"""Publication figures of a paper run, drawn from its results document (results.json) alone.

Figure 1 (the paper's Fig. 1): A, component and composed coverage against rho; B,
collisions per 10k and stop steps against rho per interface; C, fraction of calibration
repetitions within tolerance against n_cal. Figure 2 (the paper's Fig. 2): threshold
sensitivity. A reliability diagram of the conflict risk at rho = -0.9 and +0.9.

Every interface has one style (colour, marker, line style) in every figure, chosen to
survive greyscale printing: the colours are the Okabe-Ito palette and every interface also
has its own marker and dash pattern. Figures are drawn on matplotlib's Agg canvas directly
(no pyplot, no global backend state) and returned as PNG bytes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import matplotlib
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FixedLocator, NullLocator

from viz.figures import png


@dataclass(frozen=True)
class Style:
    """How one series is drawn: colour, marker and dash pattern."""

    color: str
    marker: str
    linestyle: object
    label: str


# One entry per interface name (the registry's names); `budget` covers any budget:RB.
INTERFACE_STYLES: dict[str, Style] = {
    "independence": Style("#D55E00", "o", "-", "Independence"),
    "empirical": Style("#009E73", "s", (0, (5, 2)), "Empirical"),
    "oracle": Style("#000000", "^", (0, (1, 1.5)), "Oracle"),
    "robust": Style("#0072B2", "D", (0, (6, 2, 1.5, 2)), "Robust"),
    "budget": Style("#CC79A7", "v", (0, (3, 1.5, 1, 1.5, 1, 1.5)), "Budget"),
    "conformal": Style("#E69F00", "P", (0, (8, 2)), "Conformal"),
}
COMPONENT_STYLES: dict[str, Style] = {
    "position": Style("#6E6E6E", "+", (0, (2, 1)), "Position module"),
    "velocity": Style("#9A9A9A", "x", (0, (4, 1, 1, 1)), "Velocity module"),
}
DPI = 300  # [dots per inch]
FULL_WIDTH = 7.0  # [in] two-column (IEEE text width, the paper's figure*)
RC = {
    "font.size": 8.5,
    "axes.titlesize": 9,
    "axes.labelsize": 8.5,
    "xtick.labelsize": 7.5,
    "ytick.labelsize": 7.5,
    "legend.fontsize": 7.5,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.color": "#E4E4E4",
    "grid.linewidth": 0.6,
    "lines.linewidth": 1.4,
    "lines.markersize": 4.5,
    "errorbar.capsize": 2.0,
    "legend.frameon": False,
    "savefig.dpi": DPI,
}


def interface_style(name: str) -> Style:
    """The style of an interface; `budget:RB` shares the budget style, labelled with RB."""
    if name in INTERFACE_STYLES:
        return INTERFACE_STYLES[name]
    kind, _, arg = name.partition(":")
    base = INTERFACE_STYLES.get(kind)
    if base is None:
        return Style("#888888", "*", "-", name)
    return Style(base.color, base.marker, base.linestyle, f"{base.label} (ρ̄ = {arg})")


def _kw(style: Style, **extra) -> dict:
    return {
        "color": style.color,
        "marker": style.marker,
        "linestyle": style.linestyle,
        "markerfacecolor": style.color,
        "markeredgecolor": "white" if style.color == "#000000" else style.color,
        "markeredgewidth": 0.5,
        **extra,
    }


def _same(a, b) -> bool:
    return abs(float(a) - float(b)) < 1e-9


def _interfaces(results: dict) -> list[str]:
    cfg = results["config"]
    return [*cfg["interfaces"], *cfg["extensions"]]


def _row(rows, rho, name, alpha=None):
    for r in rows:
        same = _same(r["rho"], rho) and r["interface"] == name
        if same and (alpha is None or _same(r["alpha"], alpha)):
            return r
    raise KeyError((rho, name, alpha))


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _quick_title(fig: Figure, results: dict, title: str) -> None:
    """Quick runs say so on the figure itself."""
    if results["protocol"] == "quick":
        fig.suptitle(f"{title}\n{results['label']}", fontsize=8.5, color="#B00000")


def _panel(ax, letter: str, title: str) -> None:
    ax.set_title(f"{letter}   {title}", loc="left", fontweight="bold")


def _shared_legend(fig: Figure, names: list[str], *, ncol: int | None = None) -> None:
    handles = [Line2D([], [], **_kw(interface_style(n))) for n in names]
    fig.legend(
        handles,
        [interface_style(n).label for n in names],
        loc="outside lower center",
        ncol=ncol or len(names),
        handlelength=3.2,
        columnspacing=1.6,
    )


def _rho_axis(ax, rho: list[float]) -> None:
    ax.set_xlabel("Error correlation ρ")
    ax.xaxis.set_major_locator(FixedLocator(rho))
    ax.set_xticklabels([f"{r:+.1f}".replace("-", "−") if r else "0" for r in rho])
    ax.set_xlim(min(rho) - 0.12, max(rho) + 0.12)


def figure1(results: dict) -> Figure:
    """The paper's Fig. 1: calibration and behaviour against dependence, finite calibration."""
    cfg = results["config"]
    rho = cfg["rho"]
    names = _interfaces(results)
    with matplotlib.rc_context(RC):
        fig = _new_figure(FULL_WIDTH, 5.6)
        axes = fig.subplots(2, 2)
        ax = axes[0, 0]
        level = "0.95"
        for (module, style), dodge in zip(COMPONENT_STYLES.items(), (-0.06, 0.06), strict=True):
            ys = [100 * _comp(results, r, module, level) for r in rho]
            # dodged sideways (by ±0.06 in rho) so the oracle's markers at 95% stay visible
            ax.plot(
                [r + dodge for r in rho],
                ys,
                **_kw(style, linewidth=0.9, markersize=6, markeredgewidth=1.1),
                label=style.label,
                zorder=3,
            )
        for n in names:
            ys = [100 * _cov(results, r, n, level) for r in rho]
            ax.plot(rho, ys, **_kw(interface_style(n)))
        ax.axhline(
            95.0,
            color="#555555",
            linewidth=0.8,
            linestyle=(0, (1, 2)),
            zorder=0,
            label="Nominal 95%",
        )
        ax.set_ylabel("Coverage of nominal 95% interval [%]")
        _rho_axis(ax, rho)
        ax.legend(loc="lower left", handlelength=3.0)
        _panel(ax, "A", "Component vs composed coverage")
        for ax, key, ylabel, title in (
            (axes[0, 1], "collisions_per_10k", "Collisions per 10,000 trials", "Collisions"),
            (axes[1, 0], "mean_stop_steps", "Stop steps per trial", "Stop steps"),
        ):
            rows = results["closedloop"]["rows"]
            for n in names:
                ys = [_row(rows, r, n)[key] for r in rho]
                es = [_row(rows, r, n)[f"{key}_se"] for r in rho]
                ax.errorbar(rho, ys, yerr=es, **_kw(interface_style(n)))
            ax.set_ylabel(ylabel)
            _rho_axis(ax, rho)
            _panel(ax, "B", f"{title} (α = {cfg['alpha']:g}, ± 1 SE)")
        axes[0, 1].set_ylim(bottom=0)
        ax = axes[1, 1]
        calibration = results["calibration"]
        n_grid = cfg["calibration"]["n_cal"]
        tol = 100 * cfg["calibration"]["tolerance"]
        rho_styles = (("-", "s", "#009E73", "white"), ((0, (5, 2)), "o", "#009E73", "#009E73"))
        for (ls, marker, color, face), r in zip(
            rho_styles, cfg["calibration"]["rho"], strict=False
        ):
            rows = [
                next(c for c in calibration if _same(c["rho"], r) and c["n_cal"] == n)
                for n in n_grid
            ]
            ax.errorbar(
                n_grid,
                [100 * c["fraction_within_tolerance"] for c in rows],
                yerr=[100 * c["fraction_within_tolerance_se"] for c in rows],
                color=color,
                linestyle=ls,
                marker=marker,
                markerfacecolor=face,
                markeredgecolor=color,
                label=f"Empirical, ρ = {r:+.1f}".replace("-", "−"),
            )
        exact = [
            100 * next(c for c in calibration if c["n_cal"] == n)["exact_fraction_within_tolerance"]
            for n in n_grid
        ]
        ax.plot(
            n_grid,
            exact,
            color="#000000",
            linewidth=0.9,
            linestyle=(0, (1, 1.5)),
            marker="",
            label="Exact (χ² law)",
        )
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(FixedLocator(n_grid))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticklabels([str(n) for n in n_grid])
        ax.set_xlabel("Calibration samples n_cal")
        reps = cfg["calibration"]["reps"]
        ax.set_ylabel(f"Of {reps} repetitions: within ±{tol:g} pp [%]")
        ax.set_ylim(0, 104)
        ax.legend(loc="lower right", handlelength=3.0)
        _panel(ax, "C", "Finite joint calibration (± 1 SE)")
        _shared_legend(fig, names)
        _quick_title(fig, results, "Figure 1")
    return fig


def _cov(results, rho, name, level):
    row = _row(results["openloop"], rho, name)
    return row["coverage"][next(k for k in row["coverage"] if _same(float(k), float(level)))]


def _comp(results, rho, module, level):
    row = next(c for c in results["components"] if _same(c["rho"], rho))
    return row[module][next(k for k in row[module] if _same(float(k), float(level)))]


def figure2(results: dict) -> Figure:
    """The paper's Fig. 2: collisions at rho = +0.9 and stop steps at rho = -0.9 against alpha."""
    cfg = results["config"]["sensitivity"]
    alphas = cfg["alpha"]
    names = list(cfg["interfaces"])
    rows = results["sensitivity"]["rows"]
    rho_pos, rho_neg = max(cfg["rho"]), min(cfg["rho"])
    with matplotlib.rc_context(RC):
        fig = _new_figure(FULL_WIDTH, 2.9)
        axes = fig.subplots(1, 2)
        for ax, rho, key, ylabel, letter, title in (
            (
                axes[0],
                rho_pos,
                "collisions_per_10k",
                "Collisions per 10,000 trials",
                "A",
                "Collisions",
            ),
            (axes[1], rho_neg, "mean_stop_steps", "Stop steps per trial", "B", "Stop steps"),
        ):
            for n in names:
                ys = [_row(rows, rho, n, a)[key] for a in alphas]
                es = [_row(rows, rho, n, a)[f"{key}_se"] for a in alphas]
                ax.errorbar(alphas, ys, yerr=es, **_kw(interface_style(n)))
            ax.set_xscale("log")
            ax.xaxis.set_major_locator(FixedLocator(alphas))
            ax.xaxis.set_minor_locator(NullLocator())
            ax.set_xticklabels([f"{a:g}" for a in alphas])
            ax.set_xlim(min(alphas) / 1.3, max(alphas) * 1.3)
            ax.set_xlabel("Risk threshold α")
            ax.set_ylabel(ylabel)
            r = f"{rho:+.1f}".replace("-", "−")
            _panel(ax, letter, f"{title} at ρ = {r} (± 1 SE)")
        axes[0].set_ylim(bottom=0)
        _shared_legend(fig, names)
        _quick_title(
            fig, results, f"Figure 2 (seed {cfg['seed']}, {cfg['trials']:,} trials per point)"
        )
    return fig


def reliability(results: dict, *, min_count: int = 30) -> Figure:
    """Reliability diagram of the conflict risk per interface at rho = -0.9 and +0.9.

    Bins holding fewer than `min_count` samples are not drawn (their event rate is noise).
    """
    rows = results["reliability"]
    rhos = sorted({r["rho"] for r in rows})
    names = _interfaces(results)
    with matplotlib.rc_context(RC):
        fig = _new_figure(FULL_WIDTH, 3.9)
        axes = fig.subplots(1, len(rhos), sharey=True)
        axes = list(axes) if len(rhos) > 1 else [axes]
        for ax, rho, letter in zip(axes, rhos, "ABCDEFG", strict=False):
            ax.plot([0, 1], [0, 1], color="#555555", linewidth=0.8, linestyle=(0, (1, 2)), zorder=0)
            handles, labels = [], []
            for n in names:
                row = next(r for r in rows if _same(r["rho"], rho) and r["interface"] == n)
                pts = [
                    (q, c)
                    for q, c, k in zip(
                        row["mean_risk"], row["event_rate"], row["counts"], strict=True
                    )
                    if k >= min_count and q is not None and c is not None and math.isfinite(q)
                ]
                style = interface_style(n)
                (line,) = ax.plot([p[0] for p in pts], [p[1] for p in pts], **_kw(style))
                handles.append(line)
                labels.append(f"{row['ece']:.3f}")
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1)
            ax.set_aspect("equal")
            ax.set_xlabel("Predicted conflict risk q (bin mean)")
            if ax is axes[0]:
                ax.set_ylabel("Observed conflict frequency")
            r = f"{rho:+.1f}".replace("-", "−")
            _panel(ax, letter, f"ρ = {r}")
            # The styles are named in the shared legend; each panel lists its ECE values.
            ax.legend(
                handles, labels, loc="upper left", handlelength=2.6, title="ECE", title_fontsize=7.5
            )
        _shared_legend(fig, names)
        _quick_title(fig, results, "Reliability of the conflict risk")
    return fig


FIGURES = {"figure1.png": figure1, "figure2.png": figure2, "reliability.png": reliability}


def to_png(fig: Figure) -> bytes:
    """A paper figure as PNG bytes at `DPI`."""
    return png.to_png(fig, DPI)


def render_figures(results: dict) -> dict[str, bytes]:
    """Every figure of a paper run as PNG bytes: file name -> bytes."""
    return {name: to_png(draw(results)) for name, draw in FIGURES.items()}
