"""Static x-y plots with error bars, drawn as 2D primitives for a Rerun Spatial2DView.

Rerun's time-series view can only plot against a timeline (integers or times), has no
error bars, and its legend lists every series. For batch statistics against rho or alpha
a plain figure reads better: lines and markers per interface, +-1 se error bars, tick
labels at the actual parameter values, a legend beside the frame. Each figure lives in
a plot box of PLOT_WIDTH x PLOT_HEIGHT units under its own entity; the numbers
themselves are logged separately as Scalars (see viz.recordings.batch), so nothing here
has to be read back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

PLOT_WIDTH, PLOT_HEIGHT = 10.0, 6.0  # plot box [units]
AXIS_COLOR = (150, 150, 150)
GRID_COLOR = (60, 60, 60)
LABEL_COLOR = (190, 190, 190)


@dataclass(frozen=True)
class Series:
    """One series of a plot.

    Attributes:
        name: Legend text.
        color: RGB or RGBA.
        x, y: Data coordinates (non-finite y are left out).
        se: Half-length of each error bar (None: no bars).
        style: "line" (line and markers), "marks" (short horizontal marks, e.g. an
            analytic value) or "reference" (thin line, e.g. a nominal level).
        in_legend: Whether the legend lists it.
    """

    name: str
    color: tuple
    x: np.ndarray
    y: np.ndarray
    se: np.ndarray | None = None
    style: str = "line"
    in_legend: bool = True


def nice_ticks(lo: float, hi: float, target: int = 5) -> np.ndarray:
    """Round tick values (1, 2, 5 x 10^k steps) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return np.array([0.0, 1.0])
    if hi - lo < 1e-12:
        pad = abs(lo) * 0.1 or 1.0
        lo, hi = lo - pad, hi + pad
    raw = (hi - lo) / max(target - 1, 1)
    magnitude = 10.0 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw)
    start = math.floor(lo / step + 1e-9) * step
    stop = math.ceil(hi / step - 1e-9) * step
    return np.round(np.arange(start, stop + 0.5 * step, step), 12)


def _fmt(v: float) -> str:
    return f"{v:.4g}" if v != 0 else "0"


def log_plot(
    stream: rr.RecordingStream,
    entity: str,
    series: list[Series],
    *,
    x_ticks: list[tuple[float, str]],
    x_label: str,
    y_label: str,
    y_range: tuple[float, float] | None = None,
) -> None:
    """Log one static figure under `entity` (its parent must carry the y flip).

    The y axis spans the data and error bars (rounded out to ticks) and `y_range` if given.
    """
    xs = np.array([x for x, _ in x_ticks], dtype=float)
    x_lo, x_hi = (xs.min(), xs.max()) if xs.size else (0.0, 1.0)
    if x_hi - x_lo < 1e-12:
        x_lo, x_hi = x_lo - 1.0, x_hi + 1.0
    pad = 0.06 * (x_hi - x_lo)
    x_lo, x_hi = x_lo - pad, x_hi + pad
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
    y_ticks = nice_ticks(*(finite.min(), finite.max()) if finite.size else (0.0, 1.0))
    y_lo, y_hi = float(y_ticks[0]), float(y_ticks[-1])

    def px(x):
        return (np.asarray(x, dtype=float) - x_lo) / (x_hi - x_lo) * PLOT_WIDTH

    def py(y):
        return (np.asarray(y, dtype=float) - y_lo) / (y_hi - y_lo) * PLOT_HEIGHT

    w, h = PLOT_WIDTH, PLOT_HEIGHT
    # A handful of entities per figure (each entity costs a chunk in the file).
    axes = [[[0, 0], [w, 0], [w, h], [0, h], [0, 0]]]
    axes += [[[0.0, float(py(t))], [w, float(py(t))]] for t in y_ticks[1:-1]]
    axes += [[[float(px(x)), 0.0], [float(px(x)), h]] for x in xs]
    stream.log(
        f"{entity}/axes",
        rr.LineStrips2D(
            axes,
            colors=[AXIS_COLOR] + [GRID_COLOR] * (len(axes) - 1),
            radii=[0.02] + [0.01] * (len(axes) - 1),
            draw_order=0.0,
        ),
        static=True,
    )
    # Points2D labels sit just below their point.
    text_xy = [[float(px(x)), -0.15] for x in xs]
    text_xy += [[-0.75, float(py(t)) + 0.2] for t in y_ticks]
    text_xy += [[w / 2, -0.95], [w / 2, h + 0.75]]
    stream.log(
        f"{entity}/text",
        rr.Points2D(
            text_xy,
            labels=[t for _, t in x_ticks] + [_fmt(t) for t in y_ticks] + [x_label, y_label],
            colors=[LABEL_COLOR],
            radii=0.001,
        ),
        static=True,
    )
    strips, strip_colors, strip_radii = [], [], []
    markers, marker_colors = [], []
    bars, bar_colors = [], []
    legend = []
    for s in series:
        y = np.asarray(s.y, dtype=float)
        ok = np.isfinite(y)
        x, y = px(np.asarray(s.x, dtype=float)[ok]), py(y[ok])
        if not x.size:
            continue
        if s.in_legend:
            legend.append((s.name, s.color))
        pts = np.column_stack([x, y])
        if s.style == "marks":
            for xi, yi in pts:
                strips.append([[xi - 0.18, yi], [xi + 0.18, yi]])
                strip_colors.append(s.color)
                strip_radii.append(0.035)
            continue
        strips.append(pts)
        strip_colors.append(s.color)
        strip_radii.append(0.015 if s.style == "reference" else 0.03)
        if s.style == "reference":
            continue
        markers += pts.tolist()
        marker_colors += [s.color] * len(pts)
        if s.se is None:
            continue
        se = np.nan_to_num(np.asarray(s.se, dtype=float)[ok]) / (y_hi - y_lo) * h
        for xi, yi, ei in zip(x, y, se, strict=True):
            bars += [
                [[xi - 0.08, yi - ei], [xi + 0.08, yi - ei]],
                [[xi, yi - ei], [xi, yi + ei]],
                [[xi - 0.08, yi + ei], [xi + 0.08, yi + ei]],
            ]
            bar_colors += [s.color] * 3
    if strips:
        stream.log(
            f"{entity}/lines",
            rr.LineStrips2D(strips, colors=strip_colors, radii=strip_radii, draw_order=2.0),
            static=True,
        )
    if markers:
        stream.log(
            f"{entity}/markers",
            rr.Points2D(markers, colors=marker_colors, radii=0.08, draw_order=2.5),
            static=True,
        )
    if bars:
        stream.log(
            f"{entity}/error_bars",
            rr.LineStrips2D(bars, colors=bar_colors, radii=0.015, draw_order=2.2),
            static=True,
        )
    if legend:
        stream.log(
            f"{entity}/legend",
            rr.Points2D(
                [[w + 1.8, h - 0.1 - 0.75 * i] for i in range(len(legend))],
                labels=[name for name, _ in legend],
                colors=[c for _, c in legend],
                radii=0.14,
            ),
            static=True,
        )


def plot_bounds() -> rrb.VisualBounds2D:
    """Visual bounds of one figure (the view's y points down, hence the negated range)."""
    return rrb.VisualBounds2D(x_range=[-1.6, PLOT_WIDTH + 3.6], y_range=[-(PLOT_HEIGHT + 1.2), 1.5])


def plot_view(entity: str, name: str) -> rrb.Spatial2DView:
    """A 2D view showing the figure logged under `entity`."""
    return rrb.Spatial2DView(
        origin="/", contents=[f"/{entity}/**"], name=name, visual_bounds=plot_bounds()
    )
