"""Rerun recordings of closed-loop batch statistics, against rho and against alpha.

Entities (<a>, <r>: alpha and rho as written by `%g`; <i>: the interface with ':' written
as '_'; <stat>: collisions_per_10k, swept_collisions_per_10k, mean_stop_steps,
mean_completion_time_s, timeouts):

    vs_rho/alpha_<a>/<stat>/<i>        mean, on rho_x100;  .../<i>/se  its standard error
    vs_alpha/rho_<r>/<stat>/<i>[/se]   against alpha_x100 (only when several alphas)
    vs_<x>/.../<stat>/x_range          the series view's x range (batch_common.log_x_range)
    plots/vs_<x>/.../<figure>/...      the figures (markers carry hover values)
    rows/<quantity>, table             the rows (dataframe; markdown)
    key, series_key                    the description panels

The figures go along the parameter with more values: rho for `closedloop`, alpha for the
paper's threshold-sensitivity study (rho = +-0.9, three alphas), which therefore opens on
its alpha study. They are (`FIGURES`): collisions per 10k trials; each interface's
collisions relative to the oracle's in the same matched trials (when the oracle is run),
which spreads the rates near zero that the first figure crushes; the collisions only the
swept (continuous-time) test finds, the difference of its count and the discrete one's
(swept collisions include every discrete one), instead of a near copy of the first figure;
mean stop steps; mean completion time only when it is not mean stop steps shifted (when
every row's completion time is the same drive time plus dt x its stop steps, the key says
so instead); timeouts when there are any. A figure whose values are 0 in every row is
named in the key instead of drawn.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from viz.recordings import batch_common as bc
from viz.recordings.palette import ALPHA, color_word, interface_color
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
FIGURES: dict[str, str] = {  # figure -> axis label
    "collisions_per_10k": "collisions per 10k trials",
    "collisions_vs_oracle": "collisions / the oracle's",
    "swept_only_per_10k": "swept-only collisions per 10k trials",
    "mean_stop_steps": "mean stop steps",
    "mean_completion_time_s": "mean completion time [s]",
    "timeouts": "timeouts [trials]",
}
ROW_ORDER = (
    "interface",
    "rho",
    "alpha",
    "collisions",
    "swept collisions",
    "stop steps",
    "completion time [s]",
    "timeouts",
    "trials",
)
REFERENCE = "oracle"  # the interface the ratios are to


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
        self.dt = getattr(config, "dt", None)
        self.drive_s = self._drive_time()
        self.shown = [  # the raw statistics of the series tabs: those not 0 everywhere
            stat
            for stat in CLOSEDLOOP_STATS
            if any(bc.finite(r.get(stat)) and r[stat] != 0 for r in rows)
        ]
        self.candidates = [f for f in FIGURES if self._wanted(f)]
        self.drawn = [
            f
            for f in self.candidates
            if any(
                bc.finite(v) and v != 0
                for s in self.figure_slices
                for _, values, _ in self.figure_series(s, f)
                for v in values
            )
        ]

    def _wanted(self, figure: str) -> bool:
        if figure == "collisions_vs_oracle":
            return REFERENCE in self.interfaces and len(self.interfaces) > 1
        if figure == "swept_only_per_10k":
            return all(bc.finite(r.get("swept_collisions")) for r in self.rows)
        if figure == "mean_completion_time_s":
            return self.drive_s is None
        return True

    def _drive_time(self) -> float | None:
        """The time every trial drives [s], when each row's mean completion time is it plus
        dt x its mean stop steps (no timeouts: every robot drives the same distance);
        else None."""
        if not self.dt or not self.rows:
            return None
        gaps = []
        for r in self.rows:
            t, stop = r.get("mean_completion_time_s"), r.get("mean_stop_steps")
            if not (bc.finite(t) and bc.finite(stop)) or r.get("timeouts"):
                return None
            gaps.append(t - self.dt * stop)
        if max(gaps) - min(gaps) > 1e-6 * max(1.0, abs(gaps[0])):
            return None
        return gaps[0]

    def figure_series(self, s: Slice, figure: str) -> list[tuple[str, list, list | None]]:
        """(interface, values, standard errors or None) of each line of one figure."""
        out = []
        reference = {r[s.x_key]: r for r in self.mine(s, REFERENCE)}
        for name in self.interfaces:
            mine = self.mine(s, name)
            if not mine or (figure == "collisions_vs_oracle" and name == REFERENCE):
                continue
            if figure == "collisions_vs_oracle":
                ref = [reference.get(r[s.x_key], {}).get("collisions") for r in mine]
                values = [
                    r["collisions"] / o if bc.finite(o) and o > 0 else None
                    for r, o in zip(mine, ref, strict=True)
                ]
                out.append((name, values, None))
            elif figure == "swept_only_per_10k":
                # the trials the swept test counts and the discrete one does not (the swept
                # test includes the end of each step: it finds every discrete collision)
                p = [(r["swept_collisions"] - r["collisions"]) / r["trials"] for r in mine]
                se = [(q * (1 - q) / r["trials"]) ** 0.5 for q, r in zip(p, mine, strict=True)]
                out.append((name, [1e4 * q for q in p], [1e4 * e for e in se]))
            else:
                se = [r.get(f"{figure}_se") for r in mine] if f"{figure}_se" in mine[0] else None
                out.append((name, [r.get(figure) for r in mine], se))
        return out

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
    frame = bc.figure_frame(len(study.drawn), [*study.interfaces, "oracle = 1"])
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
        ROW_ORDER,
    )
    for s in study.slices:
        _log_series(stream, study, s)
    for s in study.figure_slices:
        for figure in study.drawn:
            _log_figure(stream, study, s, figure, frame)
    stream.log("key", _key(study), static=True)
    x = study.figure_slices[0].x_key
    timeline, scale = study.timelines[x]
    first = min(r[x] for r in study.rows)
    text = bc.series_key(study.interfaces, color_word, timeline, scale, x, first)
    stream.log("series_key", rr.TextDocument(text, media_type="text/markdown"), static=True)


def _log_series(stream, study: ClosedLoopStudy, s: Slice) -> None:
    timeline, scale = study.timelines[s.x_key]
    all_ticks = bc.ticks_of(sorted({r[s.x_key] for r in s.rows}), scale)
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
        bc.log_x_range(stream, f"{s.prefix}/{stat}", timeline, all_ticks)


def _log_figure(stream, study: ClosedLoopStudy, s: Slice, figure: str, frame) -> None:
    series = []
    for name, values, se in study.figure_series(s, figure):
        i = study.interfaces.index(name)
        x = np.array([r[s.x_key] for r in study.mine(s, name)], dtype=float)
        series.append(
            Series(
                name,
                interface_color(name, i),
                x,
                np.array([bc.number(v) for v in values]),
                None if se is None else np.array([bc.number(v) for v in se]),
            )
        )
    if figure == "collisions_vs_oracle":
        xs = np.array(sorted({r[s.x_key] for r in s.rows}), dtype=float)
        series.append(Series("oracle = 1", ALPHA, xs, np.ones(xs.size), style="reference"))
    fmt = "+g" if s.x_key == "rho" else "g"
    log_plot(
        stream,
        f"plots/{s.prefix}/{figure}",
        series,
        frame=frame,
        x_ticks=bc.axis_ticks([r[s.x_key] for r in s.rows], fmt),
        x_label=s.x_key,
        y_label=FIGURES[figure],
        y_range=(0.0, 1.0) if figure in ("collisions_vs_oracle", "swept_only_per_10k") else None,
        hover={"x": s.x_key, "y": figure},
    )


def _blueprint(study: ClosedLoopStudy, frame):
    tabs = []
    for s in study.figure_slices:
        specs = [(f"plots/{s.prefix}/{f}", f"{FIGURES[f]} {s.title}") for f in study.drawn]
        tabs.append(bc.figure_tab(s.title, bc.figure_views(specs, frame), "key"))
    for s in study.figure_slices:
        tabs.append(_series_tab(study, s))
    tabs.append(bc.rows_view(study.rows, ROW_ORDER))
    return bc.batch_blueprint(tabs, study.timelines[study.figure_slices[0].x_key][0])


def _series_tab(study: ClosedLoopStudy, s: Slice):
    scale = study.timelines[s.x_key][1]
    views = []
    for stat in study.shown:
        points = [(round(r[s.x_key] * scale), r[stat]) for r in s.rows if bc.finite(r.get(stat))]
        views.append(
            bc.series_view(
                f"/{s.prefix}/{stat}",
                [entity_name(n) for n in study.interfaces if study.mine(s, n)],
                f"{CLOSEDLOOP_STATS[stat]} {s.title}",
                [round(v * scale) for v in sorted({r[s.x_key] for r in s.rows})],
                points,
            )
        )
    return bc.figure_tab(f"series {s.title}", views, "series_key")


def _key(study: ClosedLoopStudy):
    trials = getattr(study.config, "trials", "?")
    x = study.figure_slices[0].x_key
    skipped = [FIGURES[f] for f in study.candidates if f not in study.drawn]
    other = "alpha" if x == "rho" else "rho"
    lines = [
        f"#### {'Threshold study: closed loop' if x == 'alpha' else 'Closed loop'}, {trials}"
        " matched trials per condition",
        "",
        f"Each figure: a statistic against **{x}** (ticks at the values run), one line per",
        f"interface, at one {other} per tab. Bars: \u00b11 Monte Carlo standard error.",
        "Click a marker for its interface, value and se (the selection panel).",
    ]
    if "collisions_vs_oracle" in study.candidates:
        lines += [
            "",
            "**collisions / the oracle's**: each interface's collision count over the",
            "oracle's in the same trials (dashed: equal; none where the oracle has none;",
            "no bars).",
        ]
    if "swept_only_per_10k" in study.candidates:
        lines += [
            "",
            "**swept-only collisions**: trials whose boxes touch only between steps, found",
            "by the swept (continuous-time) test and not the discrete one; the swept count",
            "is the collisions count plus these.",
        ]
    if study.drive_s is not None:
        lines += [
            "",
            f"Mean completion time = {study.drive_s:g} s + {study.dt:g} s x mean stop steps in",
            "every row (no timeouts: every robot drives the same distance), so it has no",
            "figure of its own; its numbers are in **series** and **rows**.",
        ]
    lines += [
        "",
        "Colours: "
        + ", ".join(f"{n} {color_word(n)}" for n in study.interfaces)
        + " (the same in every recording; none is used for go, stop or collision).",
    ]
    if skipped:
        lines += ["", f"Not drawn, 0 in every condition: {', '.join(skipped)}."]
    timeline, scale = study.timelines[x]
    lines += [
        "",
        "**series**: the statistics as run in Rerun's time-series views, against the",
        f"`{timeline}` timeline ({x} x {scale}). **rows**: every result row.",
    ]
    return rr.TextDocument("\n".join(lines) + "\n", media_type="text/markdown")
