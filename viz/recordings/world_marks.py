"""Per-step marks of a world view, from plain arrays: robots, prediction bands, contacts.

Each function logs one kind of mark for one actor over a run's rows (`index`: the `step`
and `sim_time` columns of those rows) and takes only arrays and colours, so any world
(the crossing, or a scene of several obstacles) can draw its actors with them:

    log_robot           a box of the true size, a dot of the actor's colour in its slot,
                        a ring of the state's colour round the dot, and an arrow on the
                        steps it moves
    log_band            a prediction band: the interval the rule tests (outlined in the
                        decision's colour), its mean, and the conflict risk q written
                        over the column
    log_contact         the step whose move collided: both boxes where the move left them
                        (dashed) and a cross where they overlap; then a cross on the
                        robot that collided, for the rest of its run
    log_ellipses        one (n, k, 2) batch of ellipses, one per row (LineStrips2D)
    log_risk            log10(q / alpha) as points, only on the rows given

Positions are in world units with y up (the parent entity carries the flip).
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from viz.recordings import marks
from viz.recordings.palette import COLLISION, ESTIMATE, STATE_COLORS, packed, rgba32
from viz.recordings.rerun_io import step_index

MAX_DRAWN_HALF = 100.0  # a band this wide is drawn cut [m]


def state_colors(states) -> np.ndarray:
    """Packed colours of a list of states (go, committed, stop, arrived, timed out)."""
    table = {s: rgba32(c) for s, c in STATE_COLORS.items()}
    return np.array([table[s] for s in states], dtype=np.uint32)


def log_robot(
    log, entity: str, index, centres, states, *, half, color, slot, order, move, values=None
):
    """A robot on every row: box, dot, state ring, and an arrow where it moves.

    Args:
        centres: (n, 2) the box's centre on each row [m].
        states: n state names (the ring's colour).
        half: Half-size of the box [m]; slot: (dx, dy, radius) of the dot in the box.
        move: (n, 2) the move of each row [m] (no arrow where it is zero).
        values: Columns of values for the selection panel ({name: n values}).
    """
    n = len(states)
    dx, dy, dot = slot
    at = np.asarray(centres, dtype=float) + np.array([dx, dy])
    log.send_columns(
        entity,
        indexes=index,
        columns=[
            *rr.Boxes2D.columns(
                centers=centres,
                half_sizes=np.full((n, 2), half),
                colors=packed(color, n),
                radii=np.full(n, 0.012, np.float32),
                draw_order=np.full(n, 6.0 + 0.1 * order, np.float32),
            ),
            *rr.Points2D.columns(
                positions=at,
                colors=packed(color, n),
                radii=np.full(n, dot, np.float32),
                draw_order=np.full(n, 6.6 + 0.1 * order, np.float32),
            ),
            *(rr.AnyValues.columns(**values) if values else []),
        ],
    )
    log.send_columns(
        f"{entity}/state",
        indexes=index,
        columns=rr.Points2D.columns(
            positions=at,
            colors=state_colors(states),
            radii=np.full(n, 1.45 * dot, np.float32),
            draw_order=np.full(n, 6.5 + 0.1 * order, np.float32),
        ),
    )
    move = np.asarray(move, dtype=float)
    moving = np.abs(move).sum(axis=1) > 0
    log.send_columns(
        f"{entity}/move",
        indexes=index,
        columns=[
            *rr.Arrows2D.columns(origins=at[moving], vectors=move[moving]).partition(
                moving.astype(np.int32)
            ),
            *rr.Arrows2D.columns(
                colors=packed(color, n),
                radii=np.full(n, 0.3 * dot, np.float32),
                draw_order=np.full(n, 6.4 + 0.1 * order, np.float32),
            ),
        ],
    )


def log_band(log, entity: str, index, x: float, lo, hi, mean, states, q, *, color, q_at):
    """A prediction band per row: [lo, hi] outlined in the state's colour, its mean.

    Args:
        x: The band's x [m]; lo, hi: the interval on each row [m] (cut at 100 m).
        states: The decision of each row (go, committed, stop).
        q: The conflict risk of each row, written at (x, q_at) above the column.
    """
    lo = np.clip(np.nan_to_num(lo, nan=0.0), -MAX_DRAWN_HALF, MAX_DRAWN_HALF)
    hi = np.clip(np.nan_to_num(hi, nan=0.0), -MAX_DRAWN_HALF, MAX_DRAWN_HALF)
    n = len(lo)
    centre = np.column_stack([np.full(n, x), 0.5 * (lo + hi)])
    spine = np.stack([np.column_stack([np.full(n, x), lo]), np.column_stack([np.full(n, x), hi])])
    log.send_columns(
        entity,
        indexes=index,
        columns=[
            *rr.Boxes2D.columns(
                centers=centre,
                half_sizes=np.column_stack([np.full(n, 0.09), 0.5 * (hi - lo)]),
                colors=state_colors(states),
                radii=np.full(n, 0.022, np.float32),
                draw_order=np.full(n, 2.0, np.float32),
            ),
            *rr.LineStrips2D.columns(
                strips=spine.transpose(1, 0, 2),
                colors=packed(color, n),
                radii=np.full(n, 0.035, np.float32),
                draw_order=np.full(n, 2.5, np.float32),
            ),
            *rr.Points2D.columns(
                positions=np.column_stack([np.full(n, x), mean]),
                colors=packed(color, n),
                radii=np.full(n, 0.07, np.float32),
                draw_order=np.full(n, 3.0, np.float32),
            ),
        ],
    )
    log.send_columns(
        f"{entity}/q",
        indexes=index,
        columns=rr.Points2D.columns(
            positions=np.tile([x, q_at], (n, 1)),
            labels=[q_text(v) for v in q],
            colors=packed(color, n),
            radii=np.full(n, 1e-4, np.float32),
            draw_order=np.full(n, 30.0, np.float32),
        ),
    )


def q_text(q: float) -> str:
    """A conflict risk in at most 7 characters."""
    return f"{q:.3f}" if q >= 0.01 or q == 0 else f"{q:.1e}"


def dashed_box(cx: float, cy: float, half: float, dash: float) -> list:
    """The outline of a square as dashes (strips of two points)."""
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1)]
    return marks.dashes([(cx + half * a, cy + half * b) for a, b in corners], dash)


def overlap_centre(a, b, half: float) -> tuple[float, float]:
    """Centre of the overlap of two squares of half-size `half` centred at a and b."""
    lo = np.maximum(np.asarray(a) - half, np.asarray(b) - half)
    hi = np.minimum(np.asarray(a) + half, np.asarray(b) + half)
    c = 0.5 * (lo + hi)
    return float(c[0]), float(c[1])


def _at(log, when: tuple[int, float]) -> None:
    log.set_time("step", sequence=int(when[0]))
    log.set_time("sim_time", duration=float(when[1]))


def log_contact(log, entity: str, at, after, robot, other, *, half, label):
    """The step whose move collided (`at`: (step, sim_time)), cleared at `after` (or kept).

    Args:
        robot, other: (x, y) of the two boxes after the move [m].
        label: (anchor, text) written while the contact shows.
    """
    x, y = overlap_centre(robot, other, half)
    cross = marks.cross_strips(x, y, 0.16)
    ghosts = dashed_box(*robot, half, 0.06) + dashed_box(*other, half, 0.06)
    anchor, text = label
    _at(log, at)
    log.log(
        entity,
        rr.LineStrips2D(ghosts + cross, colors=[COLLISION], radii=0.025, draw_order=9.0),
        rr.Points2D([anchor], labels=[text], colors=[COLLISION], radii=1e-4, draw_order=30.0),
    )
    if after is not None:
        _at(log, after)
        log.log(entity, rr.Clear(recursive=True))


def log_collided_badge(log, entity: str, index, at, size: float) -> None:
    """A small collision cross on each row at `at` ((n, 2)): this robot collided."""
    at = np.asarray(at, dtype=float)
    n = len(at)
    strips = np.array([marks.cross_strips(px, py, size) for px, py in at])
    log.send_columns(
        entity,
        indexes=index,
        columns=[
            *rr.LineStrips2D.columns(strips=strips.reshape(-1, 2, 2)).partition(np.full(n, 2)),
            *rr.LineStrips2D.columns(
                colors=packed(COLLISION, n),
                radii=np.full(n, 0.2 * size, np.float32),
                draw_order=np.full(n, 7.9, np.float32),
            ),
        ],
    )


def log_ellipses(log, entity: str, index, strips, *, color, radius: float, order: float):
    """One closed strip per row: `strips` (n, k, 2), one array (no Python loop in the SDK)."""
    n = len(strips)
    log.send_columns(
        entity,
        indexes=index,
        columns=rr.LineStrips2D.columns(
            strips=np.asarray(strips),
            colors=packed(color, n),
            radii=np.full(n, radius, np.float32),
            draw_order=np.full(n, order, np.float32),
        ),
    )


def risk_ratio(q, alpha: float, floor: float) -> np.ndarray:
    """log10(q / alpha), at least `floor` (q = 0 included): 0 is the threshold."""
    q = np.asarray(q, dtype=float)
    with np.errstate(divide="ignore"):
        return np.maximum(np.log10(np.maximum(q, 0.0) / alpha), floor)


def log_risk(
    log, entity: str, steps, t, q, alpha: float, *, floor: float, color, name: str,
    marker: str | None = None, size: float = 3.0,
):  # fmt: skip
    """log10(q / alpha) as points on the given rows (a run's steps that tested q), in the
    viewer's default marker or `marker`."""
    n = len(steps)
    if not n:
        return
    shape = {} if marker is None else {"markers": [marker] * n}
    log.send_columns(
        entity,
        indexes=step_index(steps, t),
        columns=[
            *rr.Scalars.columns(scalars=risk_ratio(q, alpha, floor)),
            *rr.SeriesPoints.columns(
                colors=packed(color, n),
                names=[name] * n,
                **shape,
                marker_sizes=np.full(n, size, np.float32),
            ),
        ],
    )


def log_estimate(log, entity: str, index, positions, velocities, *, radius: float, arrow: float,
                 values: dict | None = None):  # fmt: skip
    """An obstacle's published estimate: a dot at its position and its velocity as an arrow
    (1 s long), step by step; `values` are shown beside it in the selection panel."""
    n = len(positions)
    log.send_columns(
        entity,
        indexes=index,
        columns=[
            *rr.Points2D.columns(
                positions=positions,
                colors=packed(ESTIMATE, n),
                radii=np.full(n, radius, np.float32),
                draw_order=np.full(n, 5.0, np.float32),
            ),
            *rr.Arrows2D.columns(
                origins=positions,
                vectors=velocities,
                colors=packed(ESTIMATE, n),
                radii=np.full(n, arrow, np.float32),
                draw_order=np.full(n, 5.0, np.float32),
            ),
            *(rr.AnyValues.columns(**values) if values else ()),
        ],
    )


def step_rows(steps: int, t: float) -> list:
    """The index of one row at `steps` (`step` and `sim_time`)."""
    return step_index([steps], [t])
