"""Text, grids, legends and shapes for Rerun 2D views, placed so that labels do not collide.

The viewer draws a label in screen pixels while its anchor is in scene units: the text's
top edge sits 5 px below the anchor, horizontally centred on it, whatever the zoom. These
helpers take the view's expected scale (`ppu`, pixels per scene unit at the default
layout, 1600 x 900) and offset each anchor so that the text lands where it is meant to:
beside a tick, on a legend line, left of an axis. Scenes here have y pointing up (their
parent carries the flip), so "below" is a smaller y.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import rerun as rr

from viz.recordings.palette import AXIS, GRID, TEXT

AXIS_TEXT = (150, 150, 150)  # axis names and tick labels inside a scene

LABEL_DROP_PX = 5.0  # anchor to the text's top edge (viewer constant)
LINE_PX = 15.0  # height of one line of label text
CHAR_PX = 7.0  # mean width of one character
PAD_PX = 6.0  # the label's background reaches this far beyond the text


def nice_ticks(lo: float, hi: float, target: int = 5) -> np.ndarray:
    """Round tick values (1, 2, 2.5 or 5 x 10^k apart) covering [lo, hi]."""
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


def tick_text(v: float) -> str:
    """A tick label: few digits, a true minus sign, no '-0'."""
    if abs(v) < 1e-12:
        return "0"
    return f"{v:.4g}".replace("-", "\u2212")


def text_width(text: str, ppu: float) -> float:
    """Expected width of a label's text [scene units]."""
    return len(text) * CHAR_PX / ppu


def centred_on(x: float, y: float, ppu: float) -> list[float]:
    """The anchor that centres a one-line label on (x, y)."""
    return [x, y + (LABEL_DROP_PX + 0.5 * LINE_PX) / ppu]


def left_of(x: float, y: float, text: str, ppu: float) -> list[float]:
    """The anchor of a label that ends just left of x, centred on y."""
    return centred_on(x - 0.5 * text_width(text, ppu) - PAD_PX / ppu, y, ppu)


def right_of(x: float, y: float, text: str, ppu: float) -> list[float]:
    """The anchor of a label that starts just right of x, centred on y."""
    return centred_on(x + 0.5 * text_width(text, ppu) + PAD_PX / ppu, y, ppu)


def grid_strips(xs, ys, x_range, y_range) -> np.ndarray:
    """Vertical lines at xs and horizontal lines at ys, across the given ranges: (n, 2, 2)."""
    (x0, x1), (y0, y1) = x_range, y_range
    strips = [[[float(x), y0], [float(x), y1]] for x in xs]
    strips += [[[x0, float(y)], [x1, float(y)]] for y in ys]
    return np.array(strips, dtype=float).reshape(-1, 2, 2)


def grid(xs, ys, x_range, y_range, *, radius: float) -> rr.LineStrips2D:
    """A grid (thin, under everything) at the given tick values."""
    return rr.LineStrips2D(
        grid_strips(xs, ys, x_range, y_range), colors=[GRID], radii=radius, draw_order=-10.0
    )


class Labels:
    """Labels of one entity, gathered from several helpers, drawn as one Points2D."""

    def __init__(self):
        self.anchors: list[list[float]] = []
        self.texts: list[str] = []
        self.colors: list[tuple] = []

    def add(self, anchors, texts, color=TEXT) -> Labels:
        """Labels at explicit anchors (see `centred_on`, `left_of`, `right_of`)."""
        colors = color if isinstance(color, list) else [color] * len(texts)
        self.anchors += [list(map(float, a)) for a in anchors]
        self.texts += list(texts)
        self.colors += colors
        return self

    def axis(self, *, xs=(), ys=(), x_at: float, y_at: float, ppu: float, color=AXIS) -> Labels:
        """Tick labels: xs below the line y = y_at, ys left of the line x = x_at."""
        anchors = [[float(x), y_at] for x in xs]  # the text hangs below its anchor
        texts = [tick_text(float(x)) for x in xs]
        for y in ys:
            text = tick_text(float(y))
            anchors.append(left_of(x_at, float(y), text, ppu))
            texts.append(text)
        return self.add(anchors, texts, color)

    def legend(self, entries, x: float, y_top: float, ppu: float) -> Labels:
        """Coloured labels, one per (text, colour), stacked from y_top down around x."""
        entries = list(entries)
        anchors = legend_anchors(x, y_top, len(entries), ppu)
        return self.add(anchors, [t for t, _ in entries], [c for _, c in entries])

    def points(self, draw_order: float = 30.0) -> rr.Points2D:
        return rr.Points2D(
            self.anchors, labels=self.texts, colors=self.colors, radii=1e-4, draw_order=draw_order
        )


def legend_anchors(x: float, y_top: float, n: int, ppu: float) -> list[list[float]]:
    """Anchors of n legend lines centred on x, the first line's top at y_top."""
    line = (LINE_PX + 2 * PAD_PX - 2.0) / ppu  # labels' backgrounds just apart
    return [[x, y_top - LABEL_DROP_PX / ppu - i * line] for i in range(n)]


def legend_height(n: int, ppu: float) -> float:
    """Height of a legend of n lines [scene units]."""
    return (n * (LINE_PX + 2 * PAD_PX - 2.0) + LABEL_DROP_PX) / ppu


def cross_strips(x: float, y: float, half: float) -> list[list[list[float]]]:
    """Two strokes of an X centred on (x, y)."""
    return [
        [[x - half, y - half], [x + half, y + half]],
        [[x - half, y + half], [x + half, y - half]],
    ]


def ellipse_strip(cov, scale: float, n: int = 64) -> np.ndarray:
    """Closed polyline (n + 1, 2) of {x : x' cov^-1 x = scale^2} (a segment if singular)."""
    vals, vecs = np.linalg.eigh(np.asarray(cov, dtype=float))
    angle = np.linspace(0.0, 2.0 * np.pi, n + 1)
    circle = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return scale * (circle * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T


def emptiest_corner(xs, ys, x_range, y_range, width: float = 0.3, height: float = 0.4) -> str:
    """The corner of a plot (left_top, right_top, ...) that covers the fewest data points.

    Each corner is a box of `width` x `height` of the plot; a legend placed there hides the
    least data.
    """
    x = (np.asarray(xs, dtype=float) - x_range[0]) / (x_range[1] - x_range[0])
    y = (np.asarray(ys, dtype=float) - y_range[0]) / (y_range[1] - y_range[0])
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    counts = {
        "left_top": np.sum((x < width) & (y > 1 - height)),
        "right_top": np.sum((x > 1 - width) & (y > 1 - height)),
        "left_bottom": np.sum((x < width) & (y < height)),
        "right_bottom": np.sum((x > 1 - width) & (y < height)),
    }
    return min(counts, key=lambda corner: (counts[corner], list(counts).index(corner)))


def hatch(x_range, y_range, ppu: float, line_px: float = 3.0) -> tuple[np.ndarray, float]:
    """(strips, radius) of lines that fill the rectangle x_range x y_range.

    2D views fill no shape; lines a few pixels thick, side by side and overlapping, do (an
    opaque colour: a translucent one would show the overlaps). Lines end in round caps of
    their radius: they start and stop that far inside the rectangle, whose corners come out
    slightly round; the outer lines reach a little past its top and bottom. Filling with an
    image instead would take a transform, which `rerun rrd split` drops when static.
    """
    (x0, x1), (y0, y1) = x_range, y_range
    k = max(1, int(np.ceil((y1 - y0) * ppu / line_px)))
    pitch = (y1 - y0) / k
    ys = y0 + pitch * (0.5 + np.arange(k))
    radius = 0.5 * pitch * (1.4 if k > 1 else 1.0)  # overlapping: no seams between lines
    inset = min(radius, 0.5 * (x1 - x0))
    strips = np.zeros((k, 2, 2))
    strips[:, 0, 0], strips[:, 1, 0] = x0 + inset, x1 - inset
    strips[:, :, 1] = ys[:, None]
    return strips, radius


def dashes(points, dash: float, gap: float | None = None) -> list[list[list[float]]]:
    """A polyline cut into dashes of length `dash` (scene units), `gap` apart (default: dash)."""
    gap = dash if gap is None else gap
    out = []
    pts = np.asarray(points, dtype=float)
    for a, b in itertools.pairwise(pts):
        length = float(np.hypot(*(b - a)))
        for s in np.arange(0.0, length, dash + gap):
            u, v = s / length, min(s + dash, length) / length
            out.append([(a + u * (b - a)).tolist(), (a + v * (b - a)).tolist()])
    return out


def error_plane_axes(ex: float, ey: float, ppu: float, *, line: float, grid: float):
    """An (e_p, e_v) plane's frame: the data box [-ex, ex] x [-ey, ey], the zero lines and a
    grid (`line` and `grid` their radii), tick labels and the axes' names; returns the
    `LineStrips2D` and the labels' `Points2D`."""
    xs = nice_ticks(-ex, ex, 5)
    xs = xs[(xs > -ex) & (xs < ex)]
    ys = nice_ticks(-ey, ey, 5)
    ys = ys[(ys > -ey) & (ys < ey)]
    box = [[[-ex, -ey], [ex, -ey], [ex, ey], [-ex, ey], [-ex, -ey]]]
    strips = [
        *box,
        [[-ex, 0.0], [ex, 0.0]],
        [[0.0, -ey], [0.0, ey]],
        *grid_strips(xs, ys, (-ex, ex), (-ey, ey)).tolist(),
    ]
    k = len(strips) - 3
    axes = rr.LineStrips2D(
        strips,
        radii=[line] * 3 + [grid] * k,
        colors=[(120, 120, 120)] * 3 + [GRID] * k,
        draw_order=0.0,
    )
    labels = Labels().axis(xs=xs, ys=ys, x_at=-ex, y_at=-ey, ppu=ppu)
    labels.add(
        [
            left_of(ex, -ey - 38.0 / ppu, "e_p [m]", ppu),
            right_of(-ex - 8.0 / ppu, ey + 11.0 / ppu, "e_v [m/s]", ppu),
        ],
        ["e_p [m]", "e_v [m/s]"],
        AXIS_TEXT,
    )
    return axes, labels.points(draw_order=20.0)
