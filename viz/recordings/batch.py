"""Rerun recordings of batch statistics: closed-loop and open-loop rows against rho.

Each statistic is written twice:

* as a figure (viz.recordings.plot), drawn in a 2D view: one line per interface against the
  actual rho (or alpha) values, with +-1 Monte Carlo standard error bars. This is what
  the default layout shows, because Rerun's time-series view can only plot against a
  timeline (integers or times) and has no error bars;
* as data: Scalars on a sequence timeline holding rho in hundredths, `rho_x100`
  (rho = -0.9 is -90; a finer scale such as `rho_x1000` when the values need it; the
  name is in the `timelines` property), one series per interface, with the standard
  error as a child series `se`. Hover in the "series" tab for exact values; a markdown
  table of all rows is logged too.

Closed-loop entities (<a>, <r>: alpha and rho as written by `%g`; <i>: the interface
with ':' written as '_'; <stat>: collisions_per_10k, swept_collisions_per_10k,
mean_stop_steps, mean_completion_time_s, timeouts):

    vs_rho/alpha_<a>/<stat>/<i>        mean, on rho_x100;  .../<i>/se  its standard error
    vs_alpha/rho_<r>/<stat>/<i>[/se]   against alpha_x100 (only when several alphas)
    plots/...                          the figures
    table                              the rows (TextDocument, markdown)

Open-loop entities (<h>: the horizon as written by `%g`; <l>: a level as given):

    h_<h>/coverage_<l>/<i>             composed coverage at level l
    h_<h>/coverage_<l>/<i>/analytic    analytic coverage (Gaussian truths only)
    h_<h>/{nll,brier,ece,variance}/<i>
    h_<h>/component_coverage/{position,velocity}
    h_<h>/achieved_rho
    plots/..., table
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from viz.recordings.plot import Series, log_plot, plot_view
from viz.recordings.rerun_io import (
    ALPHA_COLOR,
    FLIP_Y,
    entity_name,
    interface_color,
    write_recording,
)

CLOSEDLOOP_APPLICATION_ID = "composim_closedloop"
OPENLOOP_APPLICATION_ID = "composim_openloop"
CLOSEDLOOP_STATS: dict[str, str] = {  # statistic -> axis label
    "collisions_per_10k": "collisions per 10k trials",
    "swept_collisions_per_10k": "swept collisions per 10k trials",
    "mean_stop_steps": "mean stop steps",
    "mean_completion_time_s": "mean completion time [s]",
    "timeouts": "timeouts [trials]",
}
OPENLOOP_STATS: dict[str, str] = {
    "nll": "Gaussian NLL [nats]",
    "brier": "Brier score of the conflict risk",
    "ece": "ECE of the conflict risk",
}
TIMELINE_SCALES = (100, 1000, 10_000, 1_000_000)
MODULE_COLORS = {"position": (230, 230, 230), "velocity": (200, 170, 90)}


def value_timeline(name: str, values) -> tuple[str, int]:
    """(timeline name, scale) such that round(value * scale) is exact and one-to-one.

    E.g. rho in {-0.9, ..., 0.9} gives ("rho_x100", 100).
    """
    values = sorted({float(v) for v in values})
    for scale in TIMELINE_SCALES:
        scaled = [v * scale for v in values]
        ints = [round(x) for x in scaled]
        exact = all(
            abs(x - k) <= 1e-6 * max(1.0, abs(x)) for x, k in zip(scaled, ints, strict=True)
        )
        if exact and len(set(ints)) == len(ints):
            return f"{name}_x{scale}", scale
    return f"{name}_x{TIMELINE_SCALES[-1]}", TIMELINE_SCALES[-1]


def _ticks(values, scale: int) -> np.ndarray:
    return np.array([round(float(v) * scale) for v in values], dtype=np.int64)


def _finite(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _number(x) -> float:
    return float(x) if _finite(x) else float("nan")


def _send_series(stream, entity: str, timeline: str, ticks, values) -> None:
    """One scalar per row; rows whose value is undefined (None, NaN) are left out."""
    keep = [i for i, v in enumerate(values) if _finite(v)]
    if not keep:
        return
    stream.send_columns(
        entity,
        indexes=[rr.TimeColumn(timeline, sequence=np.asarray(ticks)[keep])],
        columns=rr.Scalars.columns(scalars=np.array([float(values[i]) for i in keep])),
    )


def _style(stream, entity: str, color, name: str, width: float = 2.0) -> None:
    stream.log(entity, rr.SeriesLines(colors=[color], names=[name], widths=width), static=True)
    stream.log(entity, rr.SeriesPoints(colors=[color], names=[name], marker_sizes=3.0), static=True)


def _axis_ticks(values, fmt: str) -> list[tuple[float, str]]:
    """Tick labels at the parameter values (at most about 9 of them labelled)."""
    values = sorted({float(v) for v in values})
    every = max(1, math.ceil(len(values) / 9))
    return [(v, format(v, fmt) if i % every == 0 else "") for i, v in enumerate(values)]


def markdown_table(rows: list[dict]) -> str:
    """The rows as a markdown table (nested dicts flattened to `key.sub` columns)."""

    def cell(v) -> str:
        if isinstance(v, float):
            return f"{v:.6g}" if math.isfinite(v) else "n/a"
        return "n/a" if v is None else str(v)

    flat = [_flatten(r) for r in rows]
    cols = list(dict.fromkeys(k for r in flat for k in r))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(k)) for k in cols) + " |" for r in flat]
    return "\n".join(lines) + "\n"


def _flatten(row: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _config_property(config) -> rr.AnyValues:
    """The config's plain fields (numbers, strings and lists of them) as a property."""
    values = {}
    for k, v in vars(config).items():
        if isinstance(v, bool | int | float | str):
            values[k] = v
        elif isinstance(v, tuple | list) and v and all(_finite(x) for x in v):
            values[k] = [float(x) for x in v]
        elif isinstance(v, tuple | list) and v and all(isinstance(x, str) for x in v):
            values[k] = list(v)
    return rr.AnyValues(**values)


def _log_common(stream, rows: list[dict], recording_name: str, prop: str, config, timelines):
    stream.send_recording_name(recording_name)
    stream.send_property(prop, _config_property(config))
    stream.send_property("timelines", rr.AnyValues(**timelines))
    stream.log("plots", FLIP_Y, static=True)
    stream.log(
        "table", rr.TextDocument(markdown_table(rows), media_type="text/markdown"), static=True
    )


def _blueprint(figure_tabs, series_tabs, timeline: str) -> rrb.Blueprint:
    table = rrb.TextDocumentView(origin="/table", name="rows")
    tabs = [*figure_tabs, *series_tabs, table]
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        rrb.TimePanel(timeline=timeline, state="collapsed"),
        collapse_panels=True,
    )


def _series_view(origin: str, name: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        origin=origin,
        contents=["+ $origin/**", "- $origin/*/se"],  # the standard errors: data, not lines
        name=name,
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop),
    )


# ----------------------------------------------------------------------------- closed loop


def record_closedloop(path: Path, config, rows: list[dict]) -> None:
    """Write closed-loop statistics per interface against rho (and alpha) to `path`.

    Args:
        path: Target .rrd file (written atomically; parent directories are created).
        config: The `sim.experiments.closedloop.ClosedLoopConfig` of the batch.
        rows: The closed-loop JSON rows (one per rho x interface x alpha).
    """
    rhos = sorted({r["rho"] for r in rows})
    alphas = sorted({r["alpha"] for r in rows})
    interfaces = list(dict.fromkeys(r["interface"] for r in rows))
    rho_timeline, rho_scale = value_timeline("rho", rhos)
    alpha_timeline, alpha_scale = value_timeline("alpha", alphas)
    slices = [(f"vs_rho/alpha_{a:g}", "rho", a, "alpha") for a in alphas]
    if len(alphas) > 1:
        slices += [(f"vs_alpha/rho_{r:g}", "alpha", r, "rho") for r in rhos]
    scales = {"rho": (rho_timeline, rho_scale), "alpha": (alpha_timeline, alpha_scale)}

    def log(stream: rr.RecordingStream) -> None:
        _log_common(
            stream,
            rows,
            f"composim closedloop ({getattr(config, 'trials', '?')} trials per condition)",
            "closedloop",
            config,
            {
                "rho_timeline": rho_timeline,
                "rho_scale": rho_scale,
                "alpha_timeline": alpha_timeline,
                "alpha_scale": alpha_scale,
            },
        )
        for prefix, x_key, fixed, fixed_key in slices:
            sub = [r for r in rows if r[fixed_key] == fixed]
            timeline, scale = scales[x_key]
            for stat, label in CLOSEDLOOP_STATS.items():
                series = []
                for i, name in enumerate(interfaces):
                    mine = sorted(
                        (r for r in sub if r["interface"] == name), key=lambda r: r[x_key]
                    )
                    if not mine:
                        continue
                    x = [r[x_key] for r in mine]
                    ticks, color = _ticks(x, scale), interface_color(name, i)
                    entity = f"{prefix}/{stat}/{entity_name(name)}"
                    _style(stream, entity, color, name)
                    _send_series(stream, entity, timeline, ticks, [r[stat] for r in mine])
                    se = [r.get(f"{stat}_se") for r in mine]
                    if any(_finite(v) for v in se):
                        _send_series(stream, f"{entity}/se", timeline, ticks, se)
                    series.append(
                        Series(
                            name,
                            color,
                            np.array(x, dtype=float),
                            np.array([_number(r[stat]) for r in mine]),
                            np.array([_number(v) for v in se]) if f"{stat}_se" in mine[0] else None,
                        )
                    )
                log_plot(
                    stream,
                    f"plots/{prefix}/{stat}",
                    series,
                    x_ticks=_axis_ticks([r[x_key] for r in sub], "+g" if x_key == "rho" else "g"),
                    x_label=f"{x_key}  ({fixed_key} {fixed:g})",
                    y_label=label
                    + ("  (bars: +-1 se)" if series and series[0].se is not None else ""),
                )

    figure_tabs, series_tabs = [], []
    for prefix, x_key, fixed, fixed_key in slices:
        title = f"vs {x_key}, {fixed_key} {fixed:g}"
        figure_tabs.append(
            rrb.Grid(
                *[
                    plot_view(f"plots/{prefix}/{stat}", f"{label} vs {x_key}")
                    for stat, label in CLOSEDLOOP_STATS.items()
                ],
                rrb.TextDocumentView(origin="/table", name="rows"),
                grid_columns=3,
                name=title,
            )
        )
        timeline = scales[x_key][0]
        series_tabs.append(
            rrb.Grid(
                *[
                    _series_view(f"/{prefix}/{stat}", f"{label} (x: {timeline})")
                    for stat, label in CLOSEDLOOP_STATS.items()
                ],
                grid_columns=3,
                name=f"series {title} (timeline {timeline})",
            )
        )
    write_recording(
        Path(path),
        CLOSEDLOOP_APPLICATION_ID,
        log,
        _blueprint(figure_tabs, series_tabs, rho_timeline),
    )


# ----------------------------------------------------------------------------- open loop


def record_openloop(path: Path, config, rows: list[dict]) -> None:
    """Write open-loop statistics per interface against rho to `path`.

    Args:
        path: Target .rrd file (written atomically; parent directories are created).
        config: The `sim.experiments.openloop.OpenLoopConfig` of the evaluation.
        rows: The open-loop JSON rows (one per rho x horizon x interface).
    """
    rho_timeline, rho_scale = value_timeline("rho", [r["rho"] for r in rows])
    horizons = sorted({r["horizon"] for r in rows})
    interfaces = list(dict.fromkeys(r["interface"] for r in rows))
    levels = list(rows[0]["coverage"]) if rows else []
    component_level = float(getattr(config, "component_level", 0.95))

    def log(stream: rr.RecordingStream) -> None:
        _log_common(
            stream,
            rows,
            f"composim openloop ({getattr(config, 'samples', '?')} samples per condition)",
            "openloop",
            config,
            {"rho_timeline": rho_timeline, "rho_scale": rho_scale},
        )
        for h in horizons:
            sub = [r for r in rows if r["horizon"] == h]
            _log_openloop_horizon(
                stream,
                f"h_{h:g}",
                sub,
                rho_timeline,
                rho_scale,
                interfaces,
                levels,
                component_level,
            )

    figure_tabs, series_tabs = [], []
    for h in horizons:
        p = f"h_{h:g}"
        names = [(f"coverage_{lv}", f"coverage at {lv} (marks: analytic)") for lv in levels]
        names += list(OPENLOOP_STATS.items())
        names.append(("component_coverage", f"each module's own {component_level:g} coverage"))
        figure_tabs.append(
            rrb.Grid(
                *[plot_view(f"plots/{p}/{stat}", f"{label} vs rho") for stat, label in names],
                grid_columns=4,
                name=f"vs rho, h = {h:g} s",
            )
        )
        series_tabs.append(
            rrb.Grid(
                *[
                    _series_view(f"/{p}/{stat}", f"{label} (x: {rho_timeline})")
                    for stat, label in names
                ],
                grid_columns=4,
                name=f"series, h = {h:g} s (timeline {rho_timeline})",
            )
        )
    write_recording(
        Path(path),
        OPENLOOP_APPLICATION_ID,
        log,
        _blueprint(figure_tabs, series_tabs, rho_timeline),
    )


def _log_openloop_horizon(stream, prefix, rows, timeline, scale, interfaces, levels, nominal):
    rhos = sorted({r["rho"] for r in rows})
    rho_ticks, x_ticks = _ticks(rhos, scale), _axis_ticks(rhos, "+g")
    x_all = np.array(rhos, dtype=float)
    by_interface = {
        name: sorted((r for r in rows if r["interface"] == name), key=lambda r: r["rho"])
        for name in interfaces
    }
    by_interface = {k: v for k, v in by_interface.items() if v}

    for level in levels:
        stat = f"coverage_{level}"
        series = []
        for i, (name, mine) in enumerate(by_interface.items()):
            color, e = interface_color(name, i), entity_name(name)
            x = [r["rho"] for r in mine]
            ticks = _ticks(x, scale)
            measured = [r["coverage"][level] for r in mine]
            analytic = [r["analytic_coverage"].get(level) for r in mine]
            _style(stream, f"{prefix}/{stat}/{e}", color, name)
            _send_series(stream, f"{prefix}/{stat}/{e}", timeline, ticks, measured)
            series.append(
                Series(name, color, np.array(x), np.array([_number(v) for v in measured]))
            )
            if any(_finite(v) for v in analytic):
                stream.log(
                    f"{prefix}/{stat}/{e}/analytic",
                    rr.SeriesPoints(
                        colors=[color],
                        names=[f"{name} analytic"],
                        markers=["cross"],
                        marker_sizes=5.0,
                    ),
                    static=True,
                )
                _send_series(stream, f"{prefix}/{stat}/{e}/analytic", timeline, ticks, analytic)
                series.append(
                    Series(
                        f"{name} analytic",
                        color,
                        np.array(x),
                        np.array([_number(v) for v in analytic]),
                        style="marks",
                        in_legend=False,
                    )
                )
        series.append(
            Series(
                f"nominal {level}",
                ALPHA_COLOR,
                x_all,
                np.full(x_all.size, float(level)),
                style="reference",
            )
        )
        log_plot(
            stream,
            f"plots/{prefix}/{stat}",
            series,
            x_ticks=x_ticks,
            x_label="rho",
            y_label=f"coverage of the {level} interval",
        )

    for stat, label in (*OPENLOOP_STATS.items(), ("variance", "predicted variance [m^2]")):
        series = []
        for i, (name, mine) in enumerate(by_interface.items()):
            color, e = interface_color(name, i), entity_name(name)
            x = [r["rho"] for r in mine]
            values = [r[stat] for r in mine]
            _style(stream, f"{prefix}/{stat}/{e}", color, name)
            _send_series(stream, f"{prefix}/{stat}/{e}", timeline, _ticks(x, scale), values)
            series.append(Series(name, color, np.array(x), np.array([_number(v) for v in values])))
        log_plot(
            stream, f"plots/{prefix}/{stat}", series, x_ticks=x_ticks, x_label="rho", y_label=label
        )

    # per rho, the same under every interface: the modules and the law, not the interface
    first = {r["rho"]: r for r in reversed(rows)}
    series = []
    for part, color in MODULE_COLORS.items():
        values = [first[rho]["component_coverage"][part] for rho in rhos]
        _style(stream, f"{prefix}/component_coverage/{part}", color, f"{part} module")
        _send_series(stream, f"{prefix}/component_coverage/{part}", timeline, rho_ticks, values)
        series.append(
            Series(f"{part} module", color, x_all, np.array([_number(v) for v in values]))
        )
    series.append(
        Series(
            f"nominal {nominal:g}",
            ALPHA_COLOR,
            x_all,
            np.full(x_all.size, nominal),
            style="reference",
        )
    )
    log_plot(
        stream,
        f"plots/{prefix}/component_coverage",
        series,
        x_ticks=x_ticks,
        x_label="rho",
        y_label=f"coverage of each module's own {nominal:g} interval",
        y_range=(nominal - 0.1, min(1.0, nominal + 0.05)),
    )
    if all(_finite(first[rho].get("achieved_rho")) for rho in rhos):
        _style(stream, f"{prefix}/achieved_rho", ALPHA_COLOR, "achieved rho")
        values = [first[rho]["achieved_rho"] for rho in rhos]
        _send_series(stream, f"{prefix}/achieved_rho", timeline, rho_ticks, values)
