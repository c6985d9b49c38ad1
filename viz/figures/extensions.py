"""Figures of the extension studies (sim.experiments.extensions), drawn from their rows alone.

coverage_map.png: analytic 95% coverage of the Gaussian interfaces over horizon x rho.
budget_guarantee.png: coverage of budget:RB against the true rho.
dependence.png: coverage of each interface for every marginal x copula at one rho.
temporal.png: collisions and stop steps when errors are correlated in time.
"""

from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib.colors import TwoSlopeNorm
from matplotlib.lines import Line2D

from viz.figures.paper import FULL_WIDTH, RC, interface_style, to_png
from viz.figures.paper import _kw as style_kwargs
from viz.figures.paper import _new_figure as new_figure

NOMINAL = 0.95


def _nominal_line(ax, level: float = NOMINAL) -> None:
    ax.axhline(level, color="#555555", linewidth=0.8, linestyle=(0, (4, 2)), zorder=0)


def coverage_map(rows: list[dict], *, label: str = "") -> object:
    """Heat maps of 95% coverage over (h, rho), one panel per interface."""
    names = list(dict.fromkeys(r["interface"] for r in rows))
    horizons = sorted({r["horizon"] for r in rows})
    rhos = sorted({r["rho"] for r in rows})
    with matplotlib.rc_context(RC):
        fig = new_figure(FULL_WIDTH, 2.4)
        axes = fig.subplots(1, len(names), sharey=True, squeeze=False)[0]
        norm = TwoSlopeNorm(vmin=0.5, vcenter=NOMINAL, vmax=1.0)
        image = None
        for ax, name in zip(axes, names, strict=True):
            grid = np.full((len(rhos), len(horizons)), np.nan)
            index_h = {h: j for j, h in enumerate(horizons)}
            index_r = {r: i for i, r in enumerate(rhos)}
            for r in rows:
                if r["interface"] == name:
                    grid[index_r[r["rho"]], index_h[r["horizon"]]] = r["coverage"]
            image = ax.pcolormesh(horizons, rhos, grid, cmap="RdBu", norm=norm, shading="nearest")
            contour = ax.contour(
                horizons, rhos, grid, levels=[NOMINAL], colors="black", linewidths=1.0
            )
            ax.clabel(contour, fmt={NOMINAL: "95%"}, fontsize=6.5)
            ax.set_title(interface_style(name).label)
            ax.set_xlabel("Horizon h [s]")
            ax.grid(False)
        axes[0].set_ylabel("Error correlation ρ")
        bar = fig.colorbar(image, ax=list(axes), shrink=0.9, pad=0.01)
        bar.set_label("Coverage of the nominal 95% interval\n(black line: exactly 95%)")
        if label:
            fig.suptitle(label, fontsize=8.5, color="#B00000")
    return fig


BOUND_DASHES = ["-", (0, (5, 2)), (0, (1, 1.5)), (0, (6, 2, 1.5, 2)), (0, (3, 1, 1, 1))]
BOUND_MARKERS = ["o", "s", "^", "D", "v"]


def budget_guarantee(rows: list[dict], *, label: str = "") -> object:
    """Coverage of budget:RB against the true rho: at least nominal iff rho <= RB (h > 0)."""
    bounds = sorted({r["bound"] for r in rows})
    with matplotlib.rc_context(RC):
        fig = new_figure(3.5, 2.6)
        ax = fig.subplots()
        grey = np.linspace(0.0, 0.65, len(bounds))
        for i, bound in enumerate(bounds):
            sel = [r for r in rows if r["bound"] == bound]
            rho = [r["rho"] for r in sel]
            cov = [r["coverage"] for r in sel]
            ax.plot(
                rho,
                cov,
                color=str(grey[i]),
                linestyle=BOUND_DASHES[i % len(BOUND_DASHES)],
                marker=BOUND_MARKERS[i % len(BOUND_MARKERS)],
                markevery=5,
                label=f"ρ̄ = {bound:g}",
            )
            ax.axvline(bound, color=str(grey[i]), linewidth=0.5, linestyle=":")
        _nominal_line(ax)
        ax.set_xlabel("True error correlation ρ")
        ax.set_ylabel("Coverage of the nominal 95% interval")
        ax.set_title("budget:ρ̄ at h = 3 s: at least 95% exactly when ρ ≤ ρ̄", fontsize=8)
        ax.legend(loc="lower left", ncol=2)
        if label:
            fig.suptitle(label, fontsize=8.5, color="#B00000")
    return fig


def dependence(rows: list[dict], *, level: str = "0.5", label: str = "") -> object:
    """Coverage at `level` per interface for each marginal x copula (one panel per marginal)."""
    marginals = list(dict.fromkeys(r["marginals"] for r in rows))
    copulas = list(dict.fromkeys(r["dependence"] for r in rows))
    names = list(dict.fromkeys(r["interface"] for r in rows))
    nominal = float(level)
    with matplotlib.rc_context(RC):
        fig = new_figure(FULL_WIDTH, 2.5)
        axes = fig.subplots(1, len(marginals), sharey=True, squeeze=False)[0]
        width = 0.8 / len(names)
        for ax, marginal in zip(axes, marginals, strict=True):
            for k, name in enumerate(names):
                x, y, e = [], [], []
                for j, copula in enumerate(copulas):
                    for r in rows:
                        if (r["marginals"], r["dependence"], r["interface"]) == (
                            marginal,
                            copula,
                            name,
                        ):
                            x.append(j - 0.4 + width * (k + 0.5))
                            y.append(r["coverage"][level])
                            e.append(1.96 * r["coverage_se"][level])
                            if r.get("conformal_band"):
                                lo, hi = r["conformal_band"][level]
                                ax.plot(
                                    [x[-1], x[-1]],
                                    [lo, hi],
                                    color="#BBBBBB",
                                    linewidth=3.0,
                                    zorder=0,
                                    solid_capstyle="butt",
                                )
                style = interface_style(name)
                ax.errorbar(x, y, yerr=e, **{**style_kwargs(style), "linestyle": "none"})
            ax.axhline(nominal, color="#555555", linewidth=0.8, linestyle=(0, (4, 2)), zorder=0)
            ax.set_xticks(range(len(copulas)))
            ax.set_xticklabels(copulas, rotation=30)
            ax.set_title(f"{marginal} marginals")
            ax.set_xlabel("Copula")
        axes[0].set_ylabel(f"Coverage (nominal {100 * nominal:.0f}%)")
        handles = [
            Line2D([], [], **{**style_kwargs(interface_style(n)), "linestyle": "none"})
            for n in names
        ]
        fig.legend(
            handles,
            [interface_style(n).label for n in names],
            loc="outside lower center",
            ncol=len(names),
        )
        if label:
            fig.suptitle(label, fontsize=8.5, color="#B00000")
    return fig


def temporal(rows: list[dict], *, label: str = "") -> object:
    """Collisions (rho > 0) and stop steps (rho < 0) against the AR(1) coefficient phi."""
    names = list(dict.fromkeys(r["interface"] for r in rows))
    rhos = sorted({r["rho"] for r in rows})
    with matplotlib.rc_context(RC):
        fig = new_figure(FULL_WIDTH, 2.4)
        axes = fig.subplots(1, 2)
        panels = [
            (
                axes[0],
                max(rhos),
                "collisions_per_10k",
                "collisions_per_10k_se",
                "Collisions per 10,000 trials",
            ),
            (axes[1], min(rhos), "mean_stop_steps", "mean_stop_steps_se", "Stop steps per trial"),
        ]
        for ax, rho, key, se, ylabel in panels:
            for name in names:
                sel = sorted(
                    (r for r in rows if r["interface"] == name and r["rho"] == rho),
                    key=lambda r: r["temporal_phi"],
                )
                ax.errorbar(
                    [r["temporal_phi"] for r in sel],
                    [r[key] for r in sel],
                    yerr=[1.96 * r[se] for r in sel],
                    **style_kwargs(interface_style(name)),
                )
            ax.set_xlabel("Temporal correlation φ of the errors (AR(1))")
            ax.set_ylabel(ylabel)
            ax.set_title(f"ρ = {rho:+.1f}".replace("-", "−"), loc="left")
        handles = [Line2D([], [], **style_kwargs(interface_style(n))) for n in names]
        fig.legend(
            handles,
            [interface_style(n).label for n in names],
            loc="outside lower center",
            ncol=len(names),
        )
        if label:
            fig.suptitle(label, fontsize=8.5, color="#B00000")
    return fig


def render_extension_figures(
    extensions: dict[str, list[dict]], results: dict | None = None
) -> dict[str, bytes]:
    """Every extension figure as PNG bytes: file name -> bytes.

    `results` (a paper run's results document) labels quick runs on every figure.
    """
    label = results["label"] if results and results.get("protocol") == "quick" else ""
    return {
        "coverage_map.png": to_png(coverage_map(extensions["coverage_map"], label=label)),
        "budget_guarantee.png": to_png(
            budget_guarantee(extensions["budget_guarantee"], label=label)
        ),
        "dependence.png": to_png(dependence(extensions["dependence"], label=label)),
        "temporal.png": to_png(temporal(extensions["temporal"], label=label)),
    }
