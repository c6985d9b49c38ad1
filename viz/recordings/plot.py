"""Static x-y figures with error bars, drawn as 2D primitives for a Rerun Spatial2DView.

Rerun's time-series view can only plot against a timeline (integers or times) and has no
error bars. For batch statistics against rho or alpha a plain figure reads better: a line
and markers per interface at the actual parameter values, ±1 se error bars, a legend
beside the frame, values on hover (interface, x, value, se on each marker).

A figure's scene unit is one pixel of its view at the default layout (`Frame`: the view's
size at 1600 x 900), so text, which the viewer draws in pixels, sits where it is meant to:
tick labels centred on their gridlines, legend text right of its marker. The numbers are
also logged as Scalars (viz.recordings.batch) for the native views.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from viz.recordings import marks
from viz.recordings.palette import AXIS, GRID, TEXT

MARKER_PX = 4.0
LINE_PX = 1.6
CAP_PX = 4.0  # half-width of an error bar's cap


@dataclass(frozen=True)
class Series:
    """One series of a plot.

    Attributes:
        name: Legend text.
        color: RGB or RGBA.
        x, y: Data coordinates (non-finite y are left out).
        se: Half-length of each error bar (None: no bars).
        style: "line" (line and markers), "marks" (short horizontal marks, e.g. an
            analytic value) or "reference" (dashed line, e.g. a nominal level).
        in_legend: Whether the legend lists it.
        width: Line and marker size relative to the default (a wider series drawn first
            shows round a narrower one that coincides with it).
    """

    name: str
    color: tuple
    x: np.ndarray
    y: np.ndarray
    se: np.ndarray | None = None
    style: str = "line"
    in_legend: bool = True
    width: float = 1.0


@dataclass(frozen=True)
class Frame:
    """Pixel geometry of one figure: its view's size and the data box inside it.

    Attributes:
        width, height: The view's inner size at the default layout [px].
        legend_width: Room right of the data box for the legend [px].
    """

    width: float
    height: float
    legend_width: float = 110.0
    left: float = 52.0  # y tick labels
    bottom: float = 56.0  # x tick labels and the x label
    top: float = 42.0  # the y label

    @property
    def box(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the data box [px, y up]."""
        return self.left, self.bottom, self.width - self.legend_width - 18.0, self.height - self.top


def legend_width_for(names) -> float:
    """Room for a legend of these names [px]."""
    return max((len(n) for n in names), default=4) * marks.CHAR_PX + 34.0


class _Scale:
    """Data to figure pixels, for the x and y ranges of one plot."""

    def __init__(self, frame: Frame, x_range, y_range):
        self.x0, self.y0, self.x1, self.y1 = frame.box
        self.x_range, self.y_range = x_range, y_range

    def px(self, x):
        (lo, hi) = self.x_range
        return self.x0 + (np.asarray(x, dtype=float) - lo) / (hi - lo) * (self.x1 - self.x0)

    def py(self, y):
        (lo, hi) = self.y_range
        return self.y0 + (np.asarray(y, dtype=float) - lo) / (hi - lo) * (self.y1 - self.y0)

    def dy(self, d):
        (lo, hi) = self.y_range
        return np.asarray(d, dtype=float) / (hi - lo) * (self.y1 - self.y0)


def y_extent(series: list[Series], y_range=None) -> tuple[float, float]:
    """The y values the axis must show: data, error bars and `y_range` if given."""
    values = []
    for s in series:
        y = np.asarray(s.y, dtype=float)
        se = np.zeros_like(y) if s.se is None else np.nan_to_num(np.asarray(s.se, float))
        ok = np.isfinite(y)
        values += [y[ok] - se[ok], y[ok] + se[ok]]
    finite = np.concatenate(values) if values else np.array([])
    finite = finite[np.isfinite(finite)]
    if y_range is not None:
        finite = np.concatenate([finite, np.asarray(y_range, dtype=float)])
    return (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)


def log_plot(
    stream,
    entity: str,
    series: list[Series],
    *,
    frame: Frame,
    x_ticks: list[tuple[float, str]],
    x_label: str,
    y_label: str,
    y_range: tuple[float, float] | None = None,
    hover: dict[str, str] | None = None,
) -> None:
    """Log one static figure under `entity` (its parent must carry the y flip).

    The y axis spans the data and error bars (rounded out to ticks) and `y_range` if given.

    Args:
        hover: Names of the hover values of each marker: {"x": "rho", "y": "mean"}.
    """
    xs = np.array([x for x, _ in x_ticks], dtype=float)
    x_lo, x_hi = (xs.min(), xs.max()) if xs.size else (0.0, 1.0)
    if x_hi - x_lo < 1e-12:
        x_lo, x_hi = x_lo - 1.0, x_hi + 1.0
    # the outer ticks 28 px inside the box: their labels clear the y tick labels
    box_px = frame.box[2] - frame.box[0]
    pad = (x_hi - x_lo) * 28.0 / max(box_px - 56.0, 1.0)
    y_ticks = marks.nice_ticks(*y_extent(series, y_range), target=5)
    scale = _Scale(frame, (x_lo - pad, x_hi + pad), (float(y_ticks[0]), float(y_ticks[-1])))
    _log_frame(stream, entity, scale, x_ticks, y_ticks, x_label, y_label)
    _log_series(stream, entity, series, scale, hover or {"x": "x", "y": "value"})
    _log_legend(stream, entity, series, scale)


def _log_frame(stream, entity, scale: _Scale, x_ticks, y_ticks, x_label, y_label) -> None:
    """The box, gridlines at every tick, tick labels, and the axis labels."""
    x0, y0, x1, y1 = scale.x0, scale.y0, scale.x1, scale.y1
    grid = [[[float(scale.px(x)), y0], [float(scale.px(x)), y1]] for x, _ in x_ticks]
    grid += [[[x0, float(scale.py(t))], [x1, float(scale.py(t))]] for t in y_ticks[1:-1]]
    stream.log(
        f"{entity}/axes",
        rr.LineStrips2D(
            [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], *grid],
            colors=[AXIS] + [GRID] * len(grid),
            radii=[0.6] + [0.5] * len(grid),
            draw_order=0.0,
        ),
        static=True,
    )
    anchors, labels = [], []
    for x, text in _thinned(x_ticks, scale):
        anchors.append([float(scale.px(x)), y0 - 2.0])  # text hangs below its anchor
        labels.append(text)
    for t in y_ticks:
        text = marks.tick_text(float(t))
        anchors.append(marks.left_of(x0 - 2.0, float(scale.py(t)), text, 1.0))
        labels.append(text)
    anchors.append(marks.centred_on(0.5 * (x0 + x1), y0 - 42.0, 1.0))
    labels.append(x_label)
    anchors.append(marks.right_of(x0 - 40.0, y1 + 27.0, y_label, 1.0))
    labels.append(y_label)
    stream.log(
        f"{entity}/text",
        rr.Points2D(anchors, labels=labels, colors=[TEXT], radii=1e-3, draw_order=20.0),
        static=True,
    )


def _thinned(x_ticks, scale: _Scale) -> list[tuple[float, str]]:
    """The labelled ticks, every k-th one, so that neighbouring labels do not touch."""
    labelled = [(x, text) for x, text in x_ticks if text]
    if len(labelled) < 2:
        return labelled
    spacing = min(float(np.diff(scale.px([x for x, _ in labelled])).min()), 1e9)
    widest = max(len(text) for _, text in labelled) * marks.CHAR_PX + 2 * marks.PAD_PX + 4.0
    every = max(1, int(np.ceil(widest / max(spacing, 1e-9))))
    return labelled[::every]


def _dashes(x, y, dash: float = 7.0, gap: float = 5.0) -> list[list[list[float]]]:
    """A polyline cut into dashes (of `dash` px, `gap` px apart)."""
    out = []
    for (xa, ya), (xb, yb) in itertools.pairwise(zip(x, y, strict=True)):
        length = float(np.hypot(xb - xa, yb - ya))
        for start in np.arange(0.0, length, dash + gap):
            a, b = start / length, min(start + dash, length) / length
            out.append(
                [[xa + a * (xb - xa), ya + a * (yb - ya)], [xa + b * (xb - xa), ya + b * (yb - ya)]]
            )
    return out


def _log_series(stream, entity, series: list[Series], scale: _Scale, hover: dict) -> None:
    strips, colors, radii, bars, bar_colors = [], [], [], [], []
    for k, s in enumerate(series):
        y = np.asarray(s.y, dtype=float)
        ok = np.isfinite(y)
        x_data, y_data = np.asarray(s.x, dtype=float)[ok], y[ok]
        x, y = scale.px(x_data), scale.py(y_data)
        if not x.size:
            continue
        if s.style == "marks":
            pieces = [[[xi - 7.0, yi], [xi + 7.0, yi]] for xi, yi in zip(x, y, strict=True)]
        elif s.style == "reference":
            pieces = _dashes(x, y)
        else:
            pieces = [np.column_stack([x, y])]
        strips += pieces
        colors += [s.color] * len(pieces)
        radius = 0.6 if s.style == "reference" else LINE_PX if s.style == "line" else 1.4
        radii += [radius * s.width] * len(pieces)
        if s.style != "line":
            continue
        se = None if s.se is None else np.asarray(s.se, dtype=float)[ok]
        values = {"interface": [s.name] * len(x), hover["x"]: x_data, hover["y"]: y_data}
        if se is not None:
            values["se"] = se
            for xi, yi, ei in zip(x, y, np.nan_to_num(scale.dy(se)), strict=True):
                bars += [[[xi, yi - ei], [xi, yi + ei]]]
                bars += [[[xi - CAP_PX, yi - ei], [xi + CAP_PX, yi - ei]]]
                bars += [[[xi - CAP_PX, yi + ei], [xi + CAP_PX, yi + ei]]]
                bar_colors += [s.color] * 3
        stream.log(
            f"{entity}/markers/{k}",
            rr.Points2D(
                np.column_stack([x, y]),
                colors=[s.color],
                radii=MARKER_PX * s.width,
                draw_order=3.0 + 0.01 * k,  # later series on top
            ),
            rr.AnyValues(**values),
            static=True,
        )
    if strips:
        stream.log(
            f"{entity}/lines",
            rr.LineStrips2D(strips, colors=colors, radii=radii, draw_order=2.0),
            static=True,
        )
    if bars:
        stream.log(
            f"{entity}/error_bars",
            rr.LineStrips2D(bars, colors=bar_colors, radii=0.8, draw_order=2.5),
            static=True,
        )


def _log_legend(stream, entity, series: list[Series], scale: _Scale) -> None:
    entries = [s for s in series if s.in_legend and np.isfinite(np.asarray(s.y, float)).any()]
    if not entries:
        return
    x = scale.x1 + 16.0
    ys = [scale.y1 - 8.0 - 22.0 * i for i in range(len(entries))]
    dots = [(y, s) for y, s in zip(ys, entries, strict=True) if s.style != "reference"]
    dashes = [(y, s) for y, s in zip(ys, entries, strict=True) if s.style == "reference"]
    if dots:
        stream.log(
            f"{entity}/legend",
            rr.Points2D(
                [[x, y] for y, _ in dots], colors=[s.color for _, s in dots], radii=MARKER_PX
            ),
            static=True,
        )
    if dashes:  # a reference line is shown as a dash
        strips = [[[x - 6.0, y], [x - 1.0, y]] for y, _ in dashes]
        strips += [[[x + 2.0, y], [x + 6.0, y]] for y, _ in dashes]
        stream.log(
            f"{entity}/legend/dashes",
            rr.LineStrips2D(strips, colors=[s.color for _, s in dashes] * 2, radii=0.8),
            static=True,
        )
    stream.log(
        f"{entity}/legend/text",
        rr.Points2D(
            [
                marks.right_of(x + MARKER_PX + 2.0, y, s.name, 1.0)
                for y, s in zip(ys, entries, strict=True)
            ],
            labels=[s.name for s in entries],
            colors=[s.color for s in entries],
            radii=1e-3,
        ),
        static=True,
    )


def plot_bounds(frame: Frame) -> rrb.VisualBounds2D:
    """Visual bounds of one figure (the view's y points down, hence the negated range)."""
    return rrb.VisualBounds2D(x_range=[0.0, frame.width], y_range=[-frame.height, 0.0])


def plot_view(entity: str, name: str, frame: Frame) -> rrb.Spatial2DView:
    """A 2D view showing the figure logged under `entity`."""
    return rrb.Spatial2DView(
        origin="/", contents=[f"/{entity}/**"], name=name, visual_bounds=plot_bounds(frame)
    )
