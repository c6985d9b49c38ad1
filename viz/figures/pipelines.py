"""Figures of the pipeline study (sim.experiments.pipelines), drawn from its rows alone.

pipelines_collisions.png: collisions per 10k trials per scene, pipeline variant and
interface, `product` filled and `union` hatched, with Monte Carlo standard errors; a
variant that was not run is marked so.
pipelines_excess.png: each interface's collisions minus the oracle's on the same trials
(paired), per 10k, with the standard error of the paired difference.
openloop_correlation.png: the open loop's emergent correlation of (e_p, e_v) and the errors'
autocorrelations across steps, measured (±1.96 se) beside their closed forms.
openloop_coverage.png: each interface's coverage of the future position at each horizon,
measured (markers) beside its analytic value (lines), per pipeline.
"""

from __future__ import annotations

import math

import matplotlib
import numpy as np

from viz.figures import png
from viz.figures.paper import FULL_WIDTH, RC, Style
from viz.figures.paper import _new_figure as new_figure
from viz.figures.paper import interface_style as paper_style
from viz.figures.scenes import HATCH, legend_handles

TRACKER = Style("#7B3F9E", "X", (0, (2, 1)), "Tracker (filter's P)")
NOT_RUN = "#999999"
DPI = 200  # [dots per inch] study figures, for the screen (the paper's are 300)


def interface_style(name: str) -> Style:
    return TRACKER if name == "tracker" else paper_style(name)


def _names(rows, key):
    return list(dict.fromkeys(r[key] for r in rows if r.get(key)))


def _grid(n: int, most: int = 3):
    cols = min(most, n)
    return cols, math.ceil(n / cols)


def _legend(fig, names, combines) -> None:
    handles = legend_handles(names, combines, interface_style, HATCH)
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 7),
               fontsize=6.5)  # fmt: skip


def _bars(rows: list[dict], value: str, se: str, ylabel: str, skip=()) -> object:
    """One panel per scene: variants along x, a bar per interface and combination."""
    scenes, variants = _names(rows, "scene"), _names(rows, "pipeline")
    names = [n for n in _names(rows, "interface") if n not in skip]
    combines = _names(rows, "combine")
    by = {(r["scene"], r["pipeline"], r.get("interface"), r.get("combine")): r for r in rows}
    cols, lines = _grid(len(scenes), 1)
    with matplotlib.rc_context(RC):
        fig = new_figure(FULL_WIDTH, 2.0 * lines + 0.7)
        axes = fig.subplots(lines, cols, squeeze=False).ravel()
        slots = len(names) * len(combines)
        width = 0.84 / slots
        for ax, scene in zip(axes, scenes, strict=False):
            for v, variant in enumerate(variants):
                if any(
                    r["scene"] == scene and r["pipeline"] == variant and r["status"] != "ran"
                    for r in rows
                ):
                    ax.text(v, 0.0, "not run", rotation=90, ha="center", va="bottom",
                            fontsize=6, color=NOT_RUN)  # fmt: skip
                    continue
                for j, name in enumerate(names):
                    style = interface_style(name)
                    for m, combine in enumerate(combines):
                        r = by.get((scene, variant, name, combine))
                        if r is None or r[value] is None:
                            continue
                        x = v - 0.42 + width * (j * len(combines) + m + 0.5)
                        ax.bar(
                            x, r[value], width, yerr=r[se], color=style.color,
                            hatch=HATCH[combine], linewidth=0.3,
                            edgecolor="white" if not HATCH[combine] else "#333333",
                            error_kw={"elinewidth": 0.6, "capsize": 0.8},
                        )  # fmt: skip
            ax.axhline(0.0, color="#333333", linewidth=0.5)
            labels = [v.replace("+", "\n+") for v in variants]
            ax.set_xticks(np.arange(len(variants)), labels, fontsize=6.5)
            ax.set_xlim(-0.6, len(variants) - 0.4)
            ax.set_title(scene)
            ax.set_ylabel(ylabel)
            ax.grid(axis="x", visible=False)
        for ax in axes[len(scenes) :]:
            ax.set_visible(False)
        _legend(fig, names, combines)
    return fig


def collisions(rows: list[dict], openloop: list[dict]) -> object:
    return _bars(rows, "collisions_per_10k", "collisions_per_10k_se", "Collisions per 10k")


def excess(rows: list[dict], openloop: list[dict]) -> object:
    return _bars(
        rows, "excess_over_oracle_per_10k", "excess_over_oracle_per_10k_se",
        "Collisions − oracle's, per 10k", skip=("oracle",),
    )  # fmt: skip


def _measured(ax, x, rows, color, marker, label=None) -> None:
    y = [r["measured"] for r in rows]
    err = [1.96 * r["se"] for r in rows]
    ax.errorbar(x, y, yerr=err, fmt=marker, color=color, markersize=3.5, linewidth=0.8,
                label=label)  # fmt: skip
    for xi, r in zip(x, rows, strict=True):
        ax.plot([xi - 0.25, xi + 0.25], [r["closed_form"]] * 2, color="#333333", linewidth=1.0)


def correlation(rows: list[dict], openloop: list[dict]) -> object:
    """(a) corr(e_p, e_v) per pipeline; (b) the autocorrelations at each lag."""
    loop = [r for r in openloop if r["quantity"] != "not run"]
    pipelines = _names(loop, "pipeline")
    with matplotlib.rc_context(RC):
        fig = new_figure(FULL_WIDTH, 2.6)
        left, right = fig.subplots(1, 2, width_ratios=(1, 2))
        corr = [next(r for r in loop if r["pipeline"] == p and r["quantity"] == "correlation")
                for p in pipelines]  # fmt: skip
        _measured(left, np.arange(len(pipelines)), corr, "#D55E00", "o")
        left.set_xticks(np.arange(len(pipelines)), pipelines, rotation=30, ha="right")
        left.set_ylabel("corr(e_p, e_v)")
        left.set_title("Emergent correlation (bar: closed form)")
        kinds = [("position_autocorrelation", "#0072B2", "s", "e_p"),
                 ("velocity_autocorrelation", "#009E73", "D", "e_v"),
                 ("mirror_correlation", "#CC79A7", "^", "e_p, opposite lane")]  # fmt: skip
        labels, x0 = [], 0
        for p in pipelines:
            for quantity, color, marker, what in kinds:
                got = [r for r in loop if r["pipeline"] == p and r["quantity"] == quantity]
                for r in got:
                    lag = f" lag {r['lag']}" if r.get("lag") is not None else ""
                    _measured(right, [x0], [r], color, marker)
                    labels.append(f"{p}: {what}{lag}")
                    x0 += 1
        right.set_xticks(np.arange(len(labels)), labels, rotation=60, ha="right", fontsize=5.5)
        right.axhline(0.0, color="#999999", linewidth=0.5)
        right.set_ylabel("Correlation")
        right.set_title("Across steps and obstacles (bar: closed form)")
        for ax in (left, right):
            ax.grid(axis="x", visible=False)
    return fig


def coverage(rows: list[dict], openloop: list[dict]) -> object:
    """Composed 95% coverage of the future position against tau, per pipeline."""
    loop = [r for r in openloop if r["quantity"] == "composed_coverage"]
    pipelines = _names(loop, "pipeline")
    names = _names(loop, "interface")
    cols, lines = _grid(len(pipelines), 3)
    with matplotlib.rc_context(RC):
        fig = new_figure(FULL_WIDTH, 2.0 * lines + 0.5)
        axes = fig.subplots(lines, cols, squeeze=False, sharey=True).ravel()
        for ax, p in zip(axes, pipelines, strict=False):
            for name in names:
                got = sorted(
                    (r for r in loop if r["pipeline"] == p and r["interface"] == name),
                    key=lambda r: r["tau"],
                )
                if not got:
                    continue
                style = interface_style(name)
                tau = [r["tau"] for r in got]
                ax.plot(tau, [r["closed_form"] for r in got], color=style.color,
                        linestyle=style.linestyle, linewidth=1.0)  # fmt: skip
                ax.errorbar(tau, [r["measured"] for r in got],
                            yerr=[1.96 * r["se"] for r in got], fmt=style.marker,
                            color=style.color, markersize=3.0, linewidth=0.6)  # fmt: skip
            ax.axhline(0.95, color="#999999", linewidth=0.6, linestyle=":")
            ax.set_title(p)
            ax.set_xlabel("τ [s]")
        for ax in axes[len(pipelines) :]:
            ax.set_visible(False)
        for ax in axes[::cols]:
            ax.set_ylabel("Coverage of nominal 95%")
        handles = [
            matplotlib.lines.Line2D([], [], color=interface_style(n).color,
                                    marker=interface_style(n).marker,
                                    linestyle=interface_style(n).linestyle,
                                    label=interface_style(n).label)
            for n in names
        ]  # fmt: skip
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=6.5)
    return fig


FIGURES = {
    "pipelines_collisions.png": collisions,
    "pipelines_excess.png": excess,
    "openloop_correlation.png": correlation,
    "openloop_coverage.png": coverage,
}


def render_pipeline_figures(rows: list[dict], openloop: list[dict]) -> dict[str, bytes]:
    """Every figure of the study as PNG bytes: file name -> bytes (the open-loop figures
    only when the open loop has rows)."""
    out = {}
    has_loop = any(r["quantity"] != "not run" for r in openloop)
    for name, draw in FIGURES.items():
        if name.startswith("openloop") and not has_loop:
            continue
        if not name.startswith("openloop") and not any(r["status"] == "ran" for r in rows):
            continue
        if name == "pipelines_excess.png" and not any(r.get("interface") == "oracle" for r in rows):
            continue  # no oracle: no excess over it
        out[name] = png.to_png(draw(rows, openloop), DPI)
    return out
