"""Rerun recordings of open-loop statistics against rho, one set of tabs per horizon.

Entities (<h>: the horizon as written by `%g`; <l>: a level as given; <i>: the interface
with ':' written as '_'):

    h_<h>/coverage_<l>/<i>             composed coverage at level l, on rho_x100
    h_<h>/coverage_<l>/<i>/analytic    analytic coverage (Gaussian truths only)
    h_<h>/{nll,brier,ece,variance}/<i>
    h_<h>/component_coverage/{position,velocity}
    h_<h>/achieved_rho
    h_<h>/<stat>/x_range               the series view's x range (the nominal level, for
                                       coverage; batch_common.log_x_range)
    plots/h_<h>/...                    the figures (markers carry hover values)
    rows/<quantity>, table             the rows (dataframe; markdown)
    key, series_key                    the description panels

Tabs: "coverage" (the default: each level and each module's own coverage), "scores" (NLL,
Brier, ECE, variance), "series" (Rerun's time-series views), "rows".
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from viz.recordings import batch_common as bc
from viz.recordings.palette import ALPHA, color_word, interface_color
from viz.recordings.plot import Frame, Series, log_plot
from viz.recordings.rerun_io import (
    application_id_of,
    content_id,
    entity_name,
    write_recording,
)

OPENLOOP_APPLICATION_ID = "composim_openloop"
OPENLOOP_STATS: dict[str, str] = {
    "nll": "Gaussian NLL [nats]",
    "brier": "Brier score of the conflict risk",
    "ece": "ECE of the conflict risk",
    "variance": "predicted variance [m^2]",
}
MODULE_COLORS = {"position": (230, 230, 230), "velocity": (200, 170, 90)}
MODULE_WIDTHS = {"position": 2.6, "velocity": 1.0}  # position drawn wide, velocity on it
ROW_ORDER = (
    "interface",
    "rho",
    "horizon [s]",
    "coverage",
    "analytic coverage",
    "nll [nats]",
    "brier score",
    "ece (15 bins)",
    "variance [m^2]",
    "module coverage",
    "achieved rho",
    "samples",
)


class OpenLoopStudy:
    """The rows of an open-loop evaluation, by horizon and interface."""

    def __init__(self, config, rows: list[dict]):
        self.config, self.rows = config, rows
        self.timeline, self.scale = bc.value_timeline("rho", [r["rho"] for r in rows])
        self.horizons = sorted({r["horizon"] for r in rows})
        self.interfaces = list(dict.fromkeys(r["interface"] for r in rows))
        self.levels = list(rows[0]["coverage"]) if rows else []
        self.nominal = float(getattr(config, "component_level", 0.95))

    def at(self, h: float) -> dict[str, list[dict]]:
        """Interface -> its rows at horizon h, by rho."""
        out = {}
        for name in self.interfaces:
            mine = sorted(
                (r for r in self.rows if r["horizon"] == h and r["interface"] == name),
                key=lambda r: r["rho"],
            )
            if mine:
                out[name] = mine
        return out

    def rhos(self, h: float) -> list[float]:
        return sorted({r["rho"] for r in self.rows if r["horizon"] == h})


def record_openloop(path: Path, config, rows: list[dict]) -> None:
    """Write open-loop statistics per interface against rho to `path`.

    Args:
        path: Target .rrd file (written atomically; parent directories are created).
        config: The `sim.experiments.openloop.OpenLoopConfig` of the evaluation.
        rows: The open-loop JSON rows (one per rho x horizon x interface).
    """
    study = OpenLoopStudy(config, rows)
    recording_id = content_id("openloop", json.dumps(rows, sort_keys=True, default=str))
    write_recording(
        Path(path),
        application_id_of(OPENLOOP_APPLICATION_ID, recording_id),
        lambda stream: _log(stream, study),
        _blueprint(study),
        recording_id=recording_id,
    )


def _coverage_frame(study: OpenLoopStudy, names) -> Frame:
    return bc.figure_frame(len(study.levels) + 1, names)


def _scores_frame(study: OpenLoopStudy) -> Frame:
    return bc.figure_frame(len(OPENLOOP_STATS), study.interfaces)


def _log(stream, study: OpenLoopStudy) -> None:
    bc.log_common(
        stream,
        study.rows,
        f"composim openloop ({getattr(study.config, 'samples', '?')} samples per condition)",
        "openloop",
        study.config,
        {"rho_timeline": study.timeline, "rho_scale": study.scale},
        ROW_ORDER,
    )
    for h in study.horizons:
        prefix = f"h_{h:g}"
        for level in study.levels:
            _log_coverage(stream, study, h, prefix, level)
        for stat in OPENLOOP_STATS:
            _log_score(stream, study, h, prefix, stat)
        _log_components(stream, study, h, prefix)
        ticks = bc.ticks_of(study.rhos(h), study.scale)
        for level in study.levels:
            bc.log_x_range(
                stream,
                f"{prefix}/coverage_{level}",
                study.timeline,
                ticks,
                float(level),
                f"nominal {level}",
            )
        for stat in OPENLOOP_STATS:
            bc.log_x_range(stream, f"{prefix}/{stat}", study.timeline, ticks)
    stream.log("key", _key(study), static=True)
    text = bc.series_key(
        study.interfaces,
        color_word,
        study.timeline,
        study.scale,
        "rho",
        min(r["rho"] for r in study.rows),
        ["", "Grey, in the coverage views: the nominal level."],
    )
    stream.log("series_key", rr.TextDocument(text, media_type="text/markdown"), static=True)


def _log_coverage(stream, study: OpenLoopStudy, h: float, prefix: str, level: str) -> None:
    stat = f"coverage_{level}"
    series = []
    for i, (name, mine) in enumerate(study.at(h).items()):
        color, e = interface_color(name, i), entity_name(name)
        x = np.array([r["rho"] for r in mine])
        ticks = bc.ticks_of(x, study.scale)
        measured = [r["coverage"][level] for r in mine]
        analytic = [r["analytic_coverage"].get(level) for r in mine]
        bc.style(stream, f"{prefix}/{stat}/{e}", color, name)
        bc.send_series(stream, f"{prefix}/{stat}/{e}", study.timeline, ticks, measured)
        series.append(Series(name, color, x, np.array([bc.number(v) for v in measured])))
        if any(bc.finite(v) for v in analytic):
            stream.log(
                f"{prefix}/{stat}/{e}/analytic",
                rr.SeriesPoints(
                    colors=[color], names=[f"{name} analytic"], markers=["cross"], marker_sizes=5.0
                ),
                static=True,
            )
            bc.send_series(stream, f"{prefix}/{stat}/{e}/analytic", study.timeline, ticks, analytic)
            marks = np.array([bc.number(v) for v in analytic])
            series.append(
                Series(f"{name} analytic", color, x, marks, style="marks", in_legend=False)
            )
    rhos = np.array(study.rhos(h), dtype=float)
    series.append(
        Series(f"nominal {level}", ALPHA, rhos, np.full(rhos.size, float(level)), style="reference")
    )
    log_plot(
        stream,
        f"plots/{prefix}/{stat}",
        series,
        frame=_coverage_frame(study, [*study.interfaces, f"nominal {level}"]),
        x_ticks=bc.axis_ticks(rhos, "+g"),
        x_label="rho",
        y_label=f"coverage of the {level} interval",
        hover={"x": "rho", "y": "coverage"},
    )


def _log_score(stream, study: OpenLoopStudy, h: float, prefix: str, stat: str) -> None:
    series = []
    for i, (name, mine) in enumerate(study.at(h).items()):
        color, e = interface_color(name, i), entity_name(name)
        x = np.array([r["rho"] for r in mine])
        values = [r[stat] for r in mine]
        bc.style(stream, f"{prefix}/{stat}/{e}", color, name)
        bc.send_series(
            stream, f"{prefix}/{stat}/{e}", study.timeline, bc.ticks_of(x, study.scale), values
        )
        series.append(Series(name, color, x, np.array([bc.number(v) for v in values])))
    log_plot(
        stream,
        f"plots/{prefix}/{stat}",
        series,
        frame=_scores_frame(study),
        x_ticks=bc.axis_ticks(study.rhos(h), "+g"),
        x_label="rho",
        y_label=OPENLOOP_STATS[stat],
        hover={"x": "rho", "y": stat},
    )


def _log_components(stream, study: OpenLoopStudy, h: float, prefix: str) -> None:
    """Each module's own coverage: the same under every interface (modules and law only)."""
    rows = [r for r in study.rows if r["horizon"] == h]
    first = {r["rho"]: r for r in reversed(rows)}
    rhos = study.rhos(h)
    x = np.array(rhos, dtype=float)
    ticks = bc.ticks_of(rhos, study.scale)
    series = []
    for part, color in MODULE_COLORS.items():
        values = [first[rho]["component_coverage"][part] for rho in rhos]
        entity = f"{prefix}/component_coverage/{part}"
        bc.style(stream, entity, color, f"{part} module")
        bc.send_series(stream, entity, study.timeline, ticks, values)
        series.append(
            Series(
                f"{part} module",
                color,
                x,
                np.array([bc.number(v) for v in values]),
                width=MODULE_WIDTHS[part],
            )
        )
    nominal = study.nominal
    series.append(
        Series(f"nominal {nominal:g}", ALPHA, x, np.full(x.size, nominal), style="reference")
    )
    log_plot(
        stream,
        f"plots/{prefix}/component_coverage",
        series,
        frame=_coverage_frame(study, [s.name for s in series]),
        x_ticks=bc.axis_ticks(rhos, "+g"),
        x_label="rho",
        y_label=f"coverage of each module's own {nominal:g} interval",
        y_range=(nominal - 0.02, min(1.0, nominal + 0.02)),
        hover={"x": "rho", "y": "coverage"},
    )
    if all(bc.finite(first[rho].get("achieved_rho")) for rho in rhos):
        bc.style(stream, f"{prefix}/achieved_rho", ALPHA, "achieved rho")
        values = [first[rho]["achieved_rho"] for rho in rhos]
        bc.send_series(stream, f"{prefix}/achieved_rho", study.timeline, ticks, values)


def _blueprint(study: OpenLoopStudy) -> rrb.Blueprint:
    tabs = []
    for h in study.horizons:
        p = f"h_{h:g}"
        frame = _coverage_frame(study, study.interfaces)  # the views' bounds: size only
        specs = [
            (f"plots/{p}/coverage_{lv}", f"coverage of the {lv} interval vs rho")
            for lv in study.levels
        ]
        specs.append(
            (f"plots/{p}/component_coverage", f"each module's own {study.nominal:g} coverage")
        )
        tabs.append(bc.figure_tab(f"coverage (h = {h:g} s)", bc.figure_views(specs, frame), "key"))
        frame = _scores_frame(study)
        specs = [(f"plots/{p}/{stat}", f"{label} vs rho") for stat, label in OPENLOOP_STATS.items()]
        tabs.append(bc.figure_tab(f"scores (h = {h:g} s)", bc.figure_views(specs, frame), "key"))
        tabs.append(_series_tab(study, h))
    tabs.append(bc.rows_view(study.rows, ROW_ORDER))
    return bc.batch_blueprint(tabs, study.timeline)


def _series_tab(study: OpenLoopStudy, h: float) -> rrb.Container:
    p = f"h_{h:g}"
    at = study.at(h)
    ticks = [round(v * study.scale) for v in study.rhos(h)]
    specs = [
        (f"coverage_{lv}", f"coverage at {lv}", lambda r, lv=lv: r["coverage"][lv])
        for lv in study.levels
    ]
    specs += [(stat, label, lambda r, stat=stat: r[stat]) for stat, label in OPENLOOP_STATS.items()]
    views = []
    for stat, label, value in specs:
        points = [
            (round(r["rho"] * study.scale), value(r))
            for mine in at.values()
            for r in mine
            if bc.finite(value(r))
        ]
        views.append(
            bc.series_view(
                f"/{p}/{stat}",
                [entity_name(n) for n in at],
                f"{label} vs rho",
                ticks,
                points,
            )
        )
    return bc.figure_tab(f"series (h = {h:g} s)", views, "series_key")


def _key(study: OpenLoopStudy) -> rr.TextDocument:
    samples = getattr(study.config, "samples", "?")
    lines = [
        f"#### Open loop, {samples} held-out error samples per condition",
        "",
        "**coverage**: the fraction of composed errors inside each interface's central",
        "interval, against rho (ticks at the values run); short marks: the analytic",
        "coverage; dashed: the nominal level. The last figure: each module's own coverage,",
        "the same under every interface: each module is calibrated whatever rho.",
        "",
        "**scores**: Gaussian NLL, Brier score and ECE of the conflict risk, and the",
        "variance each interface predicts. Click a marker for its values.",
        "",
        "Colours: "
        + ", ".join(f"{n} {color_word(n)}" for n in study.interfaces)
        + "; white and gold: the position and velocity modules (white drawn wide under",
        "gold: a white rim round gold where they coincide).",
        "",
        f"**series**: the same numbers in Rerun's time-series view, on `{study.timeline}`",
        f"(rho x {study.scale}). **rows**: every result row.",
    ]
    return rr.TextDocument("\n".join(lines) + "\n", media_type="text/markdown")
