"""What the batch recordings (closed loop, open loop) share: series, rows, keys and tabs.

Each statistic is logged as Scalars on a sequence timeline that holds the parameter in
hundredths (`rho_x100`: rho = -0.9 is -90; a finer scale such as `rho_x1000` when the
values need it; the name is in the `timelines` property), one series per interface, the
standard error as a child `se`; the rows themselves go to `rows` (one entity per quantity,
one row of values per row on the `row` timeline, for the dataframe view) and `table`
(markdown). The default tabs show figures (viz.recordings.plot) beside a key; a "series"
tab shows the same numbers in Rerun's own time-series views beside a short key of its
own (the views have no legend: the viewer's lists its entries alphabetically and over
the data), and "rows" the table.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from viz.recordings.plot import Frame, legend_width_for, plot_view
from viz.recordings.rerun_io import FLIP_Y

TIMELINE_SCALES = (100, 1000, 10_000, 1_000_000)
WINDOW_PX = (1600.0, 900.0)
CONTENT_PX = WINDOW_PX[1] - 36.0 - 36.0 - 26.0  # top bar, time panel, tab bar
TITLE_PX = 26.0
KEY_SHARE = 0.25  # of the width, for the key beside a grid of figures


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


X_RANGE = "x_range"  # the child of a series view's origin that sets its x axis


def series_x_range(ticks) -> tuple[int, int]:
    """The x range of a series view: the ticks with a margin, in round numbers.

    rho_x100 from -90 to 90 gives (-100, 100); alpha_x100 at 1, 5, 10 gives (0, 11).
    """
    lo, hi = min(ticks), max(ticks)
    span = max(hi - lo, 1)
    step = 10 ** math.floor(math.log10(span))
    x_lo = min(round_start(ticks), math.floor((lo - 0.05 * span) / step) * step)
    x_hi = math.ceil((hi + 0.05 * span) / step) * step
    return int(x_lo), int(x_hi)


def log_x_range(stream, origin: str, timeline: str, ticks, value=None, name: str = "") -> None:
    """The series `<origin>/x_range` from the view's first to its last x.

    Rerun labels a sequence axis counting from the view's first point and puts the time
    cursor on the timeline's first value: with this series first, the labels fall on
    round values (#-100, #0, #100) and the cursor on the view's left edge, clear of the
    data. With `value` None it lies far below the data (not seen); else it is a
    reference line at `value` (a nominal level) named `name`.
    """
    x_lo, x_hi = series_x_range(ticks)
    if value is None:
        value, color, name = -1e12, (0, 0, 0, 0), "x range"
    else:
        color = (150, 150, 150)
    stream.log(
        f"{origin}/{X_RANGE}", rr.SeriesLines(colors=[color], names=[name], widths=1.0), static=True
    )
    send_series(stream, f"{origin}/{X_RANGE}", timeline, [x_lo, x_hi], [value, value])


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


def log_common(
    stream, rows: list[dict], recording_name: str, prop: str, config, timelines, order=()
) -> None:
    """Name, properties, the plots' flip and the rows (table and dataframe; `log_rows`)."""
    stream.send_recording_name(recording_name)
    stream.send_property(prop, _config_property(config))
    stream.send_property("timelines", rr.AnyValues(**timelines))
    stream.log("plots", FLIP_Y, static=True)
    stream.log(
        "table", rr.TextDocument(markdown_table(rows), media_type="text/markdown"), static=True
    )
    log_rows(stream, rows, order)


# The dataframe view sorts the columns of an entity by name and sizes each to its name:
# each quantity is an entity of its own (the entities go in the order given), its columns
# short words that sort as they should (count, per 10k, se per 10k; mean, se; estimate,
# se; 0.5, 0.8),
# each name padded to its values' width.
ROW_COLUMNS: dict[str, tuple[str, str]] = {  # row key -> (quantity, column)
    "interface": ("interface", "name"),
    "rho": ("rho", "value"),
    "alpha": ("alpha", "value"),
    "horizon": ("horizon [s]", "value"),
    "trials": ("trials", "count"),
    "samples": ("samples", "count"),
    "collisions": ("collisions", "count"),
    "collisions_per_10k": ("collisions", "per 10k"),
    "collisions_per_10k_se": ("collisions", "se per 10k"),
    "swept_collisions": ("swept collisions", "count"),
    "swept_collisions_per_10k": ("swept collisions", "per 10k"),
    "swept_collisions_per_10k_se": ("swept collisions", "se per 10k"),
    "mean_stop_steps": ("stop steps", "mean"),
    "mean_stop_steps_se": ("stop steps", "se"),
    "mean_completion_time_s": ("completion time [s]", "mean"),
    "mean_completion_time_s_se": ("completion time [s]", "se"),
    "timeouts": ("timeouts", "count"),
    "nll": ("nll [nats]", "estimate"),
    "nll_se": ("nll [nats]", "se"),
    "brier": ("brier score", "estimate"),
    "brier_se": ("brier score", "se"),
    "ece": ("ece (15 bins)", "estimate"),
    "ece_se": ("ece (15 bins)", "se"),
    "variance": ("variance [m^2]", "value"),
    "achieved_rho": ("achieved rho", "value"),
}
ROW_GROUPS = {  # a nested row key -> its quantity (the column: the inner key)
    "coverage": "coverage",
    "analytic_coverage": "analytic coverage",
    "component_coverage": "module coverage",
}


def row_column(key: str) -> tuple[str, str]:
    """(quantity, column) of a flattened row key."""
    if key in ROW_COLUMNS:
        return ROW_COLUMNS[key]
    outer, _, inner = key.partition(".")
    if inner and outer in ROW_GROUPS:
        return ROW_GROUPS[outer], inner
    return key.replace("_", " ").replace(".", " "), "value"


def shown(v: float) -> float:
    """A value as the rows show it: 4 significant digits, at most 3 decimals.

    The viewer writes more than 3 decimals in groups of three (0.028 409); the exact values
    are in the series and `table`.
    """
    if not math.isfinite(v) or v == 0:
        return v
    decimals = min(3, max(0, 3 - math.floor(math.log10(abs(v)))))
    return round(v, decimals)


def row_entity(quantity: str) -> str:
    return f"rows/{rr.escape_entity_path_part(quantity)}"


def log_rows(stream, rows: list[dict], order=()) -> list[str]:
    """The rows for the dataframe view, one per row on the `row` timeline.

    Each quantity (rho, collisions, coverage, ...) is the entity rows/<quantity>, its
    columns the row's values of it (`row_column`), numbers as `shown`.

    Args:
        order: The quantities to put first, in this order (the rest follow as they come).

    Returns:
        The entities, in the order the view shows them.
    """
    flat = [flatten(r) for r in rows]
    keys = list(dict.fromkeys(k for r in flat for k in r))
    groups: dict[str, list[str]] = {}
    for key in keys:
        groups.setdefault(row_column(key)[0], []).append(key)
    quantities = [q for q in order if q in groups] + [q for q in groups if q not in order]
    index = [rr.TimeColumn("row", sequence=np.arange(len(flat)))]
    entities = []
    for quantity in quantities:
        columns = {}
        for key in groups[quantity]:
            values = [r.get(key) for r in flat]
            name = row_column(key)[1]
            if all(isinstance(v, str) for v in values):
                columns[name] = values
            elif all(_is_number(v) for v in values):
                columns[name] = np.array([shown(number(v)) for v in values])
        if not (flat and columns):
            continue
        widths = {name: _width(name, v) for name, v in columns.items()}
        header = len(f"/rows/{quantity}")  # the entity's header spans its columns
        short = max(0, header - sum(widths.values()) - 2 * (len(widths) - 1))
        last = list(columns)[-1]
        named = {
            name + " " * (widths[name] - len(name) + (short if name == last else 0)): v
            for name, v in columns.items()
        }
        stream.send_columns(
            row_entity(quantity), indexes=index, columns=rr.AnyValues.columns(**named)
        )
        entities.append("/" + row_entity(quantity))
    return entities


def _is_number(v) -> bool:
    return v is None or (isinstance(v, int | float) and not isinstance(v, bool))


def _width(name: str, values) -> int:
    """The width a column needs: its name or its widest value (the viewer cuts the rest)."""
    texts = [f'"{v}"' if isinstance(v, str) else f"{v:g}" for v in values]
    return max([len(name), *(len(t) for t in texts)])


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


def series_view(origin: str, entities: list[str], name: str, ticks, points):
    """A native time-series view of exactly these series and the origin's `x_range`.

    No wildcard: no `se` lines. No legend: the tab's key names the colours, in the
    figures' order (the viewer's legend lists series alphabetically, over the data).

    Args:
        ticks: The parameter's timeline values (the x axis spans them, in round numbers).
        points: (tick, value) of every point: the y axis spans them with a 5% margin.
    """
    x_lo, x_hi = series_x_range(ticks)
    ys = [y for _, y in points] or [0.0]
    y_lo, y_hi = min(ys), max(ys)
    if y_hi - y_lo < 1e-12:
        y_lo, y_hi = y_lo - 1.0, y_hi + 1.0
    margin = 0.05 * (y_hi - y_lo)
    return rrb.TimeSeriesView(
        origin=origin,
        contents=[f"+ $origin/{e}" for e in [*entities, X_RANGE]],
        name=name,
        axis_y=rrb.ScalarAxis(range=(y_lo - margin, y_hi + margin)),
        axis_x=rrb.TimeAxis(
            view_range=rrb.TimeRange(
                start=rrb.TimeRangeBoundary.absolute(seq=x_lo),
                end=rrb.TimeRangeBoundary.absolute(seq=x_hi),
            )
        ),
        plot_legend=rrb.PlotLegend(visible=False),
    )


def series_key(interfaces, color_word, timeline: str, scale: int, x: str, first, extra=()) -> str:
    """The key of a series tab: the colours in the figures' order and the x axis."""
    lines = [
        "#### Series",
        "",
        f"The same numbers in Rerun's time-series views, against the `{timeline}` timeline",
        f"({x} x {scale}: #{round(first * scale)} is {x} = {first:g}). Hover a point for",
        "its value.",
        "",
        "Colours: " + ", ".join(f"{n} {color_word(n)}" for n in interfaces) + ".",
        *extra,
    ]
    return "\n".join(lines) + "\n"


def row_entities(rows: list[dict], order=()) -> list[str]:
    """The entities `log_rows` writes for these rows, in its order."""
    quantities = list(dict.fromkeys(row_column(k)[0] for r in rows for k in flatten(r)))
    quantities = [q for q in order if q in quantities] + [q for q in quantities if q not in order]
    return ["/" + row_entity(q) for q in quantities]


def rows_view(rows: list[dict], order=()) -> rrb.View:
    """The dataframe of the rows, its quantities in `log_rows`' order."""
    return rrb.DataframeView(
        origin="/rows",
        name="rows",
        query=rrb.archetypes.DataframeQuery(timeline="row", entity_order=row_entities(rows, order)),
    )


def batch_blueprint(tabs: list, timeline: str) -> rrb.Blueprint:
    """Tabs (the first is active), the time panel paused and collapsed on `timeline`."""
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=0),
        # paused: a batch has no time to play through (the cursor would land anywhere)
        rrb.TimePanel(timeline=timeline, play_state="paused", state="collapsed"),
        collapse_panels=True,
    )
