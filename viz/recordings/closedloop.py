"""Rerun recordings of closed-loop batch statistics, against rho and against alpha.

Entities (<a>, <r>: alpha and rho as written by `%g`; <i>: the interface with ':' written
as '_'; <stat>: collisions_per_10k, swept_collisions_per_10k, mean_stop_steps,
mean_completion_time_s, timeouts):

    vs_rho/alpha_<a>/<stat>/<i>        mean, on rho_x100;  .../<i>/se  its standard error
    vs_alpha/rho_<r>/<stat>/<i>[/se]   against alpha_x100 (only when several alphas)
    plots/vs_<x>/.../<stat>/...        the figures (markers carry hover values)
    rows, table                        the rows (dataframe; markdown)
    key                                the description panel

The figures go along the parameter with more values: rho for `closedloop`, alpha for the
paper's threshold-sensitivity study (rho = +-0.9, three alphas), which therefore opens on
its alpha study. A statistic that is 0 in every row (timeouts, usually) keeps its series
but gets no figure; the key says so.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from viz.recordings import batch_common as bc
from viz.recordings.palette import COLOR_WORDS, interface_color
from viz.recordings.plot import Series, log_plot
from viz.recordings.rerun_io import (
    application_id_of,
    content_id,
    entity_name,
    write_recording,
)

CLOSEDLOOP_APPLICATION_ID = "composim_closedloop"
CLOSEDLOOP_STATS: dict[str, str] = {  # statistic -> axis label
    "collisions_per_10k": "collisions per 10k trials",
    "swept_collisions_per_10k": "swept collisions per 10k trials",
    "mean_stop_steps": "mean stop steps",
    "mean_completion_time_s": "mean completion time [s]",
    "timeouts": "timeouts [trials]",
}


@dataclass(frozen=True)
class Slice:
    """Rows at one value of one parameter, against the other."""

    prefix: str  # vs_rho/alpha_0.05
    x_key: str  # rho
    fixed_key: str  # alpha
    fixed: float
    rows: list

    @property
    def title(self) -> str:
        fixed = f"{self.fixed:+g}" if self.fixed_key == "rho" else f"{self.fixed:g}"
        return f"vs {self.x_key} ({self.fixed_key} {fixed})"


class ClosedLoopStudy:
    """The rows of a closed-loop batch, sliced, with what to draw."""

    def __init__(self, config, rows: list[dict]):
        self.config, self.rows = config, rows
        self.rhos = sorted({r["rho"] for r in rows})
        self.alphas = sorted({r["alpha"] for r in rows})
        self.interfaces = list(dict.fromkeys(r["interface"] for r in rows))
        self.timelines = {
            "rho": bc.value_timeline("rho", self.rhos),
            "alpha": bc.value_timeline("alpha", self.alphas),
        }
        self.slices = [self._slice("rho", "alpha", a) for a in self.alphas]
        if len(self.alphas) > 1:
            self.slices += [self._slice("alpha", "rho", r) for r in self.rhos]
        axis = "rho" if len(self.rhos) >= 3 or len(self.rhos) >= len(self.alphas) else "alpha"
        self.figure_slices = [s for s in self.slices if s.x_key == axis]
        if axis == "alpha":  # the collisions story first
            self.figure_slices.sort(key=lambda s: -s.fixed)
        self.drawn = [
            stat
            for stat in CLOSEDLOOP_STATS
            if any(bc.finite(r.get(stat)) and r[stat] != 0 for r in rows)
        ]

    def _slice(self, x_key: str, fixed_key: str, fixed: float) -> Slice:
        rows = [r for r in self.rows if r[fixed_key] == fixed]
        return Slice(f"vs_{x_key}/{fixed_key}_{fixed:g}", x_key, fixed_key, fixed, rows)

    def mine(self, s: Slice, name: str) -> list[dict]:
        return sorted((r for r in s.rows if r["interface"] == name), key=lambda r: r[s.x_key])


def record_closedloop(path: Path, config, rows: list[dict]) -> None:
    """Write closed-loop statistics per interface against rho (and alpha) to `path`.

    Args:
        path: Target .rrd file (written atomically; parent directories are created).
        config: The `sim.experiments.closedloop.ClosedLoopConfig` of the batch.
        rows: The closed-loop JSON rows (one per rho x interface x alpha).
    """
    study = ClosedLoopStudy(config, rows)
    frame = bc.figure_frame(len(study.drawn), study.interfaces)
    recording_id = content_id("closedloop", json.dumps(rows, sort_keys=True, default=str))
    write_recording(
        Path(path),
        application_id_of(CLOSEDLOOP_APPLICATION_ID, recording_id),
        lambda stream: _log(stream, study, frame),
        _blueprint(study, frame),
        recording_id=recording_id,
    )


def _log(stream, study: ClosedLoopStudy, frame) -> None:
    (rho_timeline, rho_scale), (alpha_timeline, alpha_scale) = study.timelines.values()
    bc.log_common(
        stream,
        study.rows,
        f"composim closedloop ({getattr(study.config, 'trials', '?')} trials per condition)",
        "closedloop",
        study.config,
        {
            "rho_timeline": rho_timeline,
            "rho_scale": rho_scale,
            "alpha_timeline": alpha_timeline,
            "alpha_scale": alpha_scale,
        },
    )
    for s in study.slices:
        _log_series(stream, study, s)
    for s in study.figure_slices:
        for stat in study.drawn:
            _log_figure(stream, study, s, stat, frame)
    stream.log("key", _key(study), static=True)


def _log_series(stream, study: ClosedLoopStudy, s: Slice) -> None:
    timeline, scale = study.timelines[s.x_key]
    for stat in CLOSEDLOOP_STATS:
        for i, name in enumerate(study.interfaces):
            mine = study.mine(s, name)
            if not mine:
                continue
            entity = f"{s.prefix}/{stat}/{entity_name(name)}"
            ticks = bc.ticks_of([r[s.x_key] for r in mine], scale)
            bc.style(stream, entity, interface_color(name, i), name)
            bc.send_series(stream, entity, timeline, ticks, [r[stat] for r in mine])
            se = [r.get(f"{stat}_se") for r in mine]
            if any(bc.finite(v) for v in se):
                bc.send_series(stream, f"{entity}/se", timeline, ticks, se)


def _log_figure(stream, study: ClosedLoopStudy, s: Slice, stat: str, frame) -> None:
    series = []
    for i, name in enumerate(study.interfaces):
        mine = study.mine(s, name)
        if not mine:
            continue
        se = [bc.number(r.get(f"{stat}_se")) for r in mine]
        series.append(
            Series(
                name,
                interface_color(name, i),
                np.array([r[s.x_key] for r in mine], dtype=float),
                np.array([bc.number(r[stat]) for r in mine]),
                np.array(se) if f"{stat}_se" in mine[0] else None,
            )
        )
    fmt = "+g" if s.x_key == "rho" else "g"
    log_plot(
        stream,
        f"plots/{s.prefix}/{stat}",
        series,
        frame=frame,
        x_ticks=bc.axis_ticks([r[s.x_key] for r in s.rows], fmt),
        x_label=s.x_key,
        y_label=CLOSEDLOOP_STATS[stat],
        hover={"x": s.x_key, "y": stat},
    )


def _blueprint(study: ClosedLoopStudy, frame):
    tabs = []
    for s in study.figure_slices:
        specs = [
            (f"plots/{s.prefix}/{stat}", f"{CLOSEDLOOP_STATS[stat]} {s.title}")
            for stat in study.drawn
        ]
        tabs.append(bc.figure_tab(s.title, bc.figure_views(specs, frame), "key"))
    for s in study.figure_slices:
        tabs.append(_series_tab(study, s))
    tabs.append(bc.rows_view())
    return bc.batch_blueprint(tabs, study.timelines[study.figure_slices[0].x_key][0])


def _series_tab(study: ClosedLoopStudy, s: Slice):
    timeline, scale = study.timelines[s.x_key]
    cols = bc.figure_grid(len(study.drawn))[0]
    views = []
    for stat in study.drawn:
        points = [(round(r[s.x_key] * scale), r[stat]) for r in s.rows if bc.finite(r.get(stat))]
        views.append(
            bc.series_view(
                f"/{s.prefix}/{stat}",
                [entity_name(n) for n in study.interfaces if study.mine(s, n)],
                f"{CLOSEDLOOP_STATS[stat]} (x: {s.x_key} x {scale}, on {timeline})",
                [round(v * scale) for v in sorted({r[s.x_key] for r in s.rows})],
                points,
                bc.series_height(len(study.drawn), cols),
            )
        )
    return rrb.Grid(*views, grid_columns=cols, name=f"series {s.title}")


def _key(study: ClosedLoopStudy):
    trials = getattr(study.config, "trials", "?")
    x = study.figure_slices[0].x_key
    skipped = [CLOSEDLOOP_STATS[stat] for stat in CLOSEDLOOP_STATS if stat not in study.drawn]
    other = "alpha" if x == "rho" else "rho"
    lines = [
        f"#### {'Threshold study: closed loop' if x == 'alpha' else 'Closed loop'}, {trials}"
        " matched trials per condition",
        "",
        f"Each figure: a statistic against **{x}** (ticks at the values run), one line per",
        f"interface, at one {other} per tab. Bars: \u00b11 Monte Carlo standard error.",
        "Hover a marker for its interface, value and se.",
        "",
        "Colours: "
        + ", ".join(f"{n} {COLOR_WORDS.get(n.partition(':')[0], 'pink')}" for n in study.interfaces)
        + " (the same in every recording; none is used for go, stop or collision).",
    ]
    if skipped:
        lines += ["", f"Not drawn, 0 in every condition: {', '.join(skipped)}."]
    timeline, scale = study.timelines[x]
    lines += [
        "",
        f"**series**: the same numbers in Rerun's time-series views, against the `{timeline}`",
        f"timeline ({x} x {scale}). **rows**: every result row.",
    ]
    return rr.TextDocument("\n".join(lines) + "\n", media_type="text/markdown")
