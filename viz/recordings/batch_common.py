"""What the batch recordings (closed loop, open loop) share: series, rows, keys and tabs.

Each statistic is logged as Scalars on a sequence timeline that holds the parameter in
hundredths (`rho_x100`: rho = -0.9 is -90; a finer scale such as `rho_x1000` when the
values need it; the name is in the `timelines` property), one series per interface, the
standard error as a child `se`; the rows themselves go to `rows` (one row of values per
row on the `row` timeline, for the dataframe view) and `table` (markdown). The default
tabs show figures (viz.recordings.plot) beside a key; a "series" tab shows the same numbers
in Rerun's own time-series views, and "rows" the table.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from viz.recordings.marks import emptiest_corner
from viz.recordings.plot import Frame, legend_width_for, plot_view
from viz.recordings.rerun_io import FLIP_Y

TIMELINE_SCALES = (100, 1000, 10_000, 1_000_000)
WINDOW_PX = (1600.0, 900.0)
CONTENT_PX = WINDOW_PX[1] - 36.0 - 36.0 - 26.0  # top bar, time panel, tab bar
TITLE_PX = 26.0
KEY_SHARE = 0.25  # of the width, for the key beside a grid of figures
CORNERS = {
    "left_top": rrb.Corner2D.LeftTop,
    "right_top": rrb.Corner2D.RightTop,
    "left_bottom": rrb.Corner2D.LeftBottom,
    "right_bottom": rrb.Corner2D.RightBottom,
}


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


def ticks_of(values, scale: int) -> np.ndarray:
    return np.array([round(float(v) * scale) for v in values], dtype=np.int64)


def finite(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def number(x) -> float:
    return float(x) if finite(x) else float("nan")


def send_series(stream, entity: str, timeline: str, ticks, values) -> None:
    """One scalar per row; rows whose value is undefined (None, NaN) are left out."""
    keep = [i for i, v in enumerate(values) if finite(v)]
    if not keep:
        return
    stream.send_columns(
        entity,
        indexes=[rr.TimeColumn(timeline, sequence=np.asarray(ticks)[keep])],
        columns=rr.Scalars.columns(scalars=np.array([float(values[i]) for i in keep])),
    )


def round_start(ticks) -> int:
    """A round value at or below the ticks: -100 for -90..90, 1 for 1..10."""
    lo, hi = min(ticks), max(ticks)
    step = 10 ** math.floor(math.log10(max(hi - lo, 1)))
    return int(math.floor(lo / step) * step)


def style(stream, entity: str, color, name: str, width: float = 2.0) -> None:
    """Name and colour of a series, as a line with markers."""
    stream.log(
        entity,
        rr.SeriesLines(colors=[color], names=[name], widths=width),
        rr.SeriesPoints(colors=[color], names=[name], marker_sizes=3.0),
        static=True,
    )


def axis_ticks(values, fmt: str) -> list[tuple[float, str]]:
    """Tick labels at the parameter values (at most about 9 of them labelled)."""
    values = sorted({float(v) for v in values})
    every = max(1, math.ceil(len(values) / 9))
    return [(v, _tick(v, fmt) if i % every == 0 else "") for i, v in enumerate(values)]


def _tick(v: float, fmt: str) -> str:
    return "0" if v == 0 else format(v, fmt).replace("-", "\u2212")


def markdown_table(rows: list[dict]) -> str:
    """The rows as a markdown table (nested dicts flattened to `key.sub` columns)."""

    def cell(v) -> str:
        if isinstance(v, float):
            return f"{v:.6g}" if math.isfinite(v) else "n/a"
        return "n/a" if v is None else str(v)

    flat = [flatten(r) for r in rows]
    cols = list(dict.fromkeys(k for r in flat for k in r))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(k)) for k in cols) + " |" for r in flat]
    return "\n".join(lines) + "\n"


def flatten(row: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _config_property(config) -> rr.AnyValues:
    """The config's plain fields (numbers, strings and lists of them) as a property."""
    values = {}
    for k, v in vars(config).items():
        if isinstance(v, bool | int | float | str):
            values[k] = v
        elif isinstance(v, tuple | list) and v and all(finite(x) for x in v):
            values[k] = [float(x) for x in v]
        elif isinstance(v, tuple | list) and v and all(isinstance(x, str) for x in v):
            values[k] = list(v)
    return rr.AnyValues(**values)


def log_common(stream, rows: list[dict], recording_name: str, prop: str, config, timelines):
    """Name, properties, the plots' flip and the rows (table and dataframe)."""
    stream.send_recording_name(recording_name)
    stream.send_property(prop, _config_property(config))
    stream.send_property("timelines", rr.AnyValues(**timelines))
    stream.log("plots", FLIP_Y, static=True)
    stream.log(
        "table", rr.TextDocument(markdown_table(rows), media_type="text/markdown"), static=True
    )
    log_rows(stream, rows)


# The columns that say which condition a row is; the viewer sorts columns by name within
# an entity and sizes each to its name, hence names that fit their values.
CONDITION_COLUMNS = {
    "interface": "interface name",
    "rho": "rho (correlation)",
    "alpha": "alpha (threshold)",
    "horizon": "horizon [s]",
    "trials": "trials",
}
RESULT_NAMES = {
    "nll": "nll [nats]",
    "ece": "ece (15 bins)",
    "brier": "brier score",
    "variance": "variance [m^2]",
}


def log_rows(stream, rows: list[dict]) -> None:
    """The rows for the dataframe view, one per row on the `row` timeline.

    rows/condition holds what identifies a row (interface, rho, ...), rows/result the
    rest, to 6 significant digits (the exact values are in the series and `table`).
    """
    flat = [flatten(r) for r in rows]
    keys = list(dict.fromkeys(k for r in flat for k in r))
    index = [rr.TimeColumn("row", sequence=np.arange(len(flat)))]
    for entity, chosen in (
        ("rows/condition", [k for k in keys if k in CONDITION_COLUMNS]),
        ("rows/result", [k for k in keys if k not in CONDITION_COLUMNS]),
    ):
        columns = {}
        for key in chosen:
            values = [r.get(key) for r in flat]
            if all(isinstance(v, str) for v in values):
                columns[_column_name(key, values)] = values
            elif all(_is_number(v) for v in values):
                rounded = [float(f"{number(v):.6g}") for v in values]
                columns[_column_name(key, rounded)] = np.array(rounded)
        if flat and columns:
            stream.send_columns(entity, indexes=index, columns=rr.AnyValues.columns(**columns))


def _is_number(v) -> bool:
    return v is None or (isinstance(v, int | float) and not isinstance(v, bool))


def _column_name(key: str, values) -> str:
    """A column name at least as wide as its widest value (the viewer cuts the rest)."""
    name = CONDITION_COLUMNS.get(key) or RESULT_NAMES.get(key) or key.replace(".", "_")
    widest = max((len(f"{v!r}" if isinstance(v, str) else f"{v:g}") for v in values), default=0)
    return name + " " * max(0, widest - len(name))


def figure_grid(n: int) -> tuple[int, bool]:
    """(grid columns, key inside the grid) for n figures and the key.

    The key takes the grid's free cell if there is one, else a column beside the grid.
    """
    cols = 1 if n == 1 else 2 if n <= 4 else 3
    return cols, n % cols != 0


def figure_frame(n: int, names) -> Frame:
    """The pixel frame of each of n figures laid out by `figure_grid`."""
    cols, key_inside = figure_grid(n)
    rows = -(-(n + key_inside) // cols)
    width = WINDOW_PX[0] * (1.0 if key_inside else 1.0 - KEY_SHARE) / cols - 4.0
    height = CONTENT_PX / rows - TITLE_PX
    return Frame(width, height, legend_width=legend_width_for(names))


def figure_tab(name: str, views: list[rrb.View], key_entity: str) -> rrb.Container:
    """A grid of figure views with the key in its free cell, or beside it."""
    cols, key_inside = figure_grid(len(views))
    key = rrb.TextDocumentView(origin=f"/{key_entity}", name="key")
    if key_inside:
        return rrb.Grid(*views, key, grid_columns=cols, name=name)
    grid = rrb.Grid(*views, grid_columns=cols)
    return rrb.Horizontal(grid, key, column_shares=[1.0 - KEY_SHARE, KEY_SHARE], name=name)


def figure_views(specs, frame: Frame) -> list[rrb.View]:
    """One view per (plot entity, title)."""
    return [plot_view(entity, title, frame) for entity, title in specs]


def series_view(origin: str, entities: list[str], name: str, ticks, points, height_px: float):
    """A native time-series view of exactly these series (no wildcard: no `se` lines).

    Args:
        ticks: The parameter's timeline values (the x axis spans them, in round numbers).
        points: (tick, value) of every point, to keep the legend off the data.
        height_px: The view's height at the default layout (room for the legend).
    """
    lo, hi = min(ticks), max(ticks)
    span = max(hi - lo, 1)
    step = 10 ** math.floor(math.log10(span))  # rho_x100 from -90 to 90: [-100, 100]
    x_lo = min(round_start(ticks), math.floor((lo - 0.05 * span) / step) * step)
    x_hi = math.ceil((hi + 0.05 * span) / step) * step
    xs, ys = zip(*points, strict=True) if points else ((0,), (0.0,))
    y_lo, y_hi = min(ys), max(ys)
    if y_hi - y_lo < 1e-12:
        y_lo, y_hi = y_lo - 1.0, y_hi + 1.0
    legend = min((21.0 * len(entities) + 14.0) / max(height_px - 40.0, 1.0), 0.6)
    headroom = (y_hi - y_lo) * legend * 1.1 / (1.0 - legend)  # the legend fits above the data
    top = y_hi + headroom
    corner = emptiest_corner(xs, ys, (x_lo, x_hi), (y_lo, top), 0.45, legend)
    return rrb.TimeSeriesView(
        origin=origin,
        contents=[f"+ $origin/{e}" for e in entities],
        name=name,
        axis_y=rrb.ScalarAxis(range=(y_lo - 0.05 * (y_hi - y_lo), top)),
        axis_x=rrb.TimeAxis(
            view_range=rrb.TimeRange(
                start=rrb.TimeRangeBoundary.absolute(seq=int(x_lo)),
                end=rrb.TimeRangeBoundary.absolute(seq=int(x_hi)),
            )
        ),
        plot_legend=rrb.PlotLegend(corner=CORNERS[corner]),
    )


def series_height(n_views: int, cols: int) -> float:
    """Height [px] of each of n views in a grid of `cols` columns, at the default layout."""
    return CONTENT_PX / -(-n_views // cols) - TITLE_PX


def rows_view() -> rrb.View:
    return rrb.DataframeView(
        origin="/rows", name="rows", query=rrb.archetypes.DataframeQuery(timeline="row")
    )


def batch_blueprint(tabs: list, timeline: str) -> rrb.Blueprint:
    """Tabs (the first is active), the time panel paused and collapsed on `timeline`."""
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        # paused: a batch has no time to play through (the cursor would land anywhere)
        rrb.TimePanel(timeline=timeline, play_state="paused", state="collapsed"),
        collapse_panels=True,
    )
