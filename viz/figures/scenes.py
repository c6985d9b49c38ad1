"""Figures of the scene study (sim.experiments.scenes), drawn from its rows alone.

scenes_collisions.png: collisions per 10k trials per scene, interface and rho, `product`
as filled bars and `union` as hatched ones, with their Monte Carlo standard errors.
scenes_stops.png: the mean stop steps of the same conditions (what each interface pays).
risk_composition.png: per condition, the realised collision rate per trial beside the mean
combined risk of the steps where the robot went (a per-step probability, not a per-trial
one: the two are set side by side, not on one scale), per interface and combination.
"""

from __future__ import annotations

import math

import matplotlib
import numpy as np

from viz.figures.paper import FULL_WIDTH, RC, interface_style, to_png
from viz.figures.paper import _new_figure as new_figure

HATCH = {"product": "", "union": "////", "max": "...."}


def _grid(n: int):
    cols = min(4, n)
    return cols, math.ceil(n / cols)


def _names(rows, key):
    return list(dict.fromkeys(r[key] for r in rows))


def _bars(rows: list[dict], value: str, se: str | None, ylabel: str) -> object:
    scenes, names = _names(rows, "scene"), _names(rows, "interface")
    rhos, combines = _names(rows, "rho"), _names(rows, "combine")
    by = {(r["scene"], r["rho"], r["interface"], r["combine"]): r for r in rows}
    cols, lines = _grid(len(scenes))
    with matplotlib.rc_context(RC):
        fig = new_figure(FULL_WIDTH, 1.9 * lines + 0.5)
        axes = fig.subplots(lines, cols, squeeze=False).ravel()
        width = 0.8 / (len(names) * len(combines))
        for ax, scene in zip(axes, scenes, strict=False):
            for j, name in enumerate(names):
                style = interface_style(name)
                for m, combine in enumerate(combines):
                    x = np.arange(len(rhos)) - 0.4 + width * (j * len(combines) + m + 0.5)
                    got = [by[(scene, rho, name, combine)] for rho in rhos]
                    y = [g[value] for g in got]
                    err = [g[se] for g in got] if se else None
                    ax.bar(
                        x, y, width, yerr=err, color=style.color, hatch=HATCH[combine],
                        edgecolor="white" if not HATCH[combine] else "#333333", linewidth=0.3,
                        error_kw={"elinewidth": 0.6, "capsize": 1.0},
                    )  # fmt: skip
            ax.set_xticks(np.arange(len(rhos)), [f"{rho:+g}" if rho else "0" for rho in rhos])
            ax.set_xlabel("Error correlation ρ", labelpad=1)
            ax.set_title(f"{scene} ({by[(scene, rhos[0], names[0], combines[0])]['obstacles']})")
            ax.grid(axis="x", visible=False)
        for ax in axes[len(scenes) :]:
            ax.set_visible(False)
        for ax in axes[::cols]:
            ax.set_ylabel(ylabel)
        handles = legend_handles(names, combines, interface_style, HATCH)
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=7)
    return fig


def collisions(rows: list[dict]) -> object:
    return _bars(rows, "collisions_per_10k", "collisions_per_10k_se", "Collisions per 10k")


def stops(rows: list[dict]) -> object:
    return _bars(rows, "mean_stop_steps", "mean_stop_steps_se", "Mean stop steps")


def risk_composition(rows: list[dict]) -> object:
    """Realised collision rate against the mean predicted combined risk of go steps."""
    names, combines = _names(rows, "interface"), _names(rows, "combine")
    markers = {"product": "o", "union": "s", "max": "^"}
    with matplotlib.rc_context(RC):
        fig = new_figure(FULL_WIDTH * 0.6, 2.8)
        ax = fig.subplots()
        for r in rows:
            style = interface_style(r["interface"])
            x, y = r["mean_go_risk"], r["collision_rate"]
            if not (np.isfinite(x) and np.isfinite(y)):
                continue
            ax.plot(x, y, markers[r["combine"]], color=style.color, markersize=3.5, alpha=0.8)
        ax.set_xlabel("Mean combined risk of the go steps")
        ax.set_ylabel("Collision rate per trial")
        handles = [
            matplotlib.lines.Line2D(
                [], [], color=interface_style(n).color, marker="o", linestyle="",
                label=interface_style(n).label,
            )
            for n in names
        ] + [
            matplotlib.lines.Line2D(
                [], [], color="#333333", marker=markers[c], linestyle="", label=c
            )
            for c in combines
        ]  # fmt: skip
        fig.legend(handles=handles, fontsize=6.5, loc="outside right upper")
    return fig


FIGURES = {
    "scenes_collisions.png": collisions,
    "scenes_stops.png": stops,
    "risk_composition.png": risk_composition,
}


def render_scene_figures(rows: list[dict]) -> dict[str, bytes]:
    """Every figure of the study as PNG bytes: file name -> bytes."""
    return {name: to_png(draw(rows)) for name, draw in FIGURES.items()}


def legend_handles(names, combines, style, hatch) -> list:
    """A figure key: a colour patch per interface (`style(name)`), then a hatched white
    patch per risk combination (`hatch[combine]`)."""
    return [matplotlib.patches.Patch(color=style(n).color, label=style(n).label) for n in names] + [
        matplotlib.patches.Patch(
            facecolor="white", edgecolor="#333333", hatch=hatch[c], label=f"combine: {c}"
        )
        for c in combines
    ]
