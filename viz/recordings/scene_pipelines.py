"""The marks of a scene trial with pipelines (SPEC section 11), drawn from its step records.

Entities (<i> the obstacle counted from 1; <k> one of its error planes: "<i>" for its
along-lane axis, "<i>/across" for the across-lane axis when that has errors; <e> the
interface as in scene_trial):

    world/obstacles/<i>/detections  this step's detection (the larger cross) and the
                                    DETECTION_TRAIL - 1 before it, fading (none for
                                    injected errors)
    world/obstacles/<i>/estimate/region   the published reports' 95% region round the
                                    estimate: the lane-frame diag(sigma_p along^2,
                                    sigma_p across^2) (a segment along the lane when the
                                    across axis is exact); the reports are exact, so it is
                                    the true position law too
    world/obstacles/<i>/regime      the regime's name beside the obstacle (with regimes)
    errors/true_covariance/<k>      95% ellipse of the true joint law of (e_p, e_v) at this
                                    step, tilted by the dependence the pipeline makes;
                                    /edge its dark outline
    errors/reported/<k>             95% ellipse of the published marginals,
                                    diag(sigma_p^2, sigma_v^2): axis-aligned (dashed)
    errors/<e>/covariance/<k>       95% ellipse of the (e_p, e_v) covariance <e> composes
                                    at its tau (none for an empirical law: conformal)
    errors/sample/<k>               this step's error (e_p, e_v); errors/history/<k> every
                                    one so far
    errors/axes/<k>                 the plane's data box, ticks and axis names (static)
    covariance/<k>/true/<q>         the true law's sigma_p [m], sigma_v [m/s] (the reports)
                                    and rho, per step (lines)
    covariance/<k>/filter/<q>       a Kalman filter's sqrt P_pp, sqrt P_vv and P's
                                    correlation, per step (points)
    covariance/regime/<i>/<step>, risk/regime/<i>/<step>
                                    a vertical line at the step where obstacle i's regime
                                    switches
    log/regime/<i>                  the switch (TextLog, in the decision log)

Every number is a record's (`sim.experiments.scene_trial.PipelineStep`); only the
geometry of the marks (ellipse outlines, dashes, the fading) is made here.
"""

from __future__ import annotations

import math

import numpy as np
import rerun as rr

from estimators.plane import ellipse_points
from viz.recordings import marks
from viz.recordings.palette import ESTIMATE, TEXT, TRUTH, interface_color, packed, rgba32
from viz.recordings.rerun_io import entity_name, step_index
from viz.recordings.scene_layout import (
    ErrorPlane,
    SceneView,
    cov_to_view,
    plane_steps,
    shown_switches,
    to_view,
)
from viz.recordings.trial_scene import ELLIPSE_SCALE, RISK_FLOOR

DETECTION_TRAIL = 6  # detections shown per step, the current one included
REGION_LEVEL = 0.95
ELLIPSE_POINTS = 48
HISTORY = (150, 150, 150)
REGIME = (215, 190, 140)  # a regime switch: sand, a hue of its own (the time cursor is white)
# The covariance plot's three quantities: one colour each, the true law's as lines, the
# filter's as points of that colour.
SERIES = (
    ("sigma_p", "sigma_p [m]", TRUTH, "circle"),
    ("sigma_v", "sigma_v [m/s]", (160, 160, 160), "square"),
    ("rho", "rho", (150, 220, 235), "diamond"),
)


def _rows(n: int, dt: float) -> list:
    steps = np.arange(n)
    return step_index(steps, np.round(steps * dt, 9))


def log_pipeline_world(log, replay, view: SceneView, longest, i: int) -> None:
    """Obstacle i's detections, its estimate's published region and its regime's name."""
    obs = [s.obstacles[i] for s in longest.steps]
    n = len(obs)
    index = _rows(n, replay.dt)
    e = f"world/obstacles/{i + 1}"
    if obs[0].pipeline.detection is not None:
        _log_detections(log, replay, view, f"{e}/detections", [o.pipeline.detection for o in obs])
    mean = to_view(replay, [o.estimate for o in obs])
    cov = cov_to_view(replay, [o.pipeline.estimate_cov for o in obs])
    region = region_strips(mean, cov, [o.pipeline.estimate_rank for o in obs], view.world_ppu)
    _send_strip_rows(log, f"{e}/estimate/region", index, region, 1.5 / view.world_ppu, 4.5)
    if replay.scene.obstacles[i].regimes:
        half = replay.scene.obstacles[i].w
        ppu = view.world_ppu
        truth = to_view(replay, [o.position for o in obs])
        names = [o.pipeline.regime for o in obs]
        at = truth + np.array([half + 6.0 / ppu, half + 4.0 / ppu - marks.LINE_PX / ppu])
        log.send_columns(
            f"{e}/regime",
            indexes=index,
            columns=rr.Points2D.columns(
                positions=at + np.array([[0.5 * marks.CHAR_PX * len(t) / ppu, 0.0] for t in names]),
                labels=names,
                colors=packed(TEXT, n),
                radii=np.full(n, 1e-4, np.float32),
                draw_order=np.full(n, 25.0, np.float32),
            ),
        )


def region_strips(mean, cov, ranks, ppu: float) -> list[list[np.ndarray]]:
    """Per row, the strips of the REGION_LEVEL region of N(mean, cov): its ellipse, or for
    rank 1 its segment with a tick across each end (it lies on the lane, under the
    interfaces' predictions: the ticks show where it ends)."""
    ellipses = ellipse_points(mean, cov, REGION_LEVEL, n=ELLIPSE_POINTS)
    out = []
    for m, strip, rank in zip(mean, ellipses, ranks, strict=True):
        if rank != 1:
            out.append([strip])
            continue
        ends = (strip[0], strip[ELLIPSE_POINTS // 2])  # the ends of the segment
        d = ends[0] - m
        norm = float(np.hypot(*d))
        tick = 7.0 / ppu * (np.array([-d[1], d[0]]) / norm if norm > 0 else np.array([1.0, 0.0]))
        out.append([np.array(ends), *(np.array([p - tick, p + tick]) for p in ends)])
    return out


def _log_detections(log, replay, view: SceneView, entity: str, detections) -> None:
    """Per step, the last DETECTION_TRAIL detections as small crosses (on the lane they
    stand out from the estimate's dot and region), the oldest faintest, this step's
    largest."""
    points = to_view(replay, detections)
    n = len(points)
    strips, colors, lengths = [], [], []
    r, g, b = ESTIMATE
    for k in range(n):
        first = max(0, k - DETECTION_TRAIL + 1)
        for j in range(first, k + 1):
            age = k - j  # 0: this step's
            half = (6.0 if age == 0 else 4.0) / view.world_ppu
            x, y = points[j]
            strips += [[[x - half, y - half], [x + half, y + half]],
                       [[x - half, y + half], [x + half, y - half]]]  # fmt: skip
            alpha = round(255 * (1.0 - age / DETECTION_TRAIL))
            colors += [rgba32((r, g, b, alpha))] * 2
        lengths.append(2 * (k + 1 - first))
    total = len(strips)
    log.send_columns(
        entity,
        indexes=_rows(n, replay.dt),
        columns=rr.LineStrips2D.columns(
            strips=np.array(strips),
            colors=np.array(colors, dtype=np.uint32),
            radii=np.full(total, 1.2 / view.world_ppu, np.float32),
            draw_order=np.full(total, 4.8, np.float32),
        ).partition(np.array(lengths, dtype=np.int32)),
    )


def _send_strip_rows(log, entity: str, index, rows, radius: float, order: float) -> None:
    """Per step, a row of strips drawn in the estimate's colour (the published region, the
    reported marginals): `rows[k]` the strips of step k."""
    n = len(rows)
    log.send_columns(
        entity,
        indexes=index,
        columns=[
            *rr.LineStrips2D.columns(strips=[s for row in rows for s in row]).partition(
                np.array([len(row) for row in rows], dtype=np.int32)
            ),
            *rr.LineStrips2D.columns(
                colors=packed(ESTIMATE, n),
                radii=np.full(n, radius, np.float32),
                draw_order=np.full(n, order, np.float32),
            ),
        ],
    )


def _matrix(c) -> np.ndarray:
    return np.array([[c[0], c[1]], [c[1], c[2]]], dtype=float)


def _ellipses(covs) -> np.ndarray:
    """(n, 65, 2) outlines of the 95% (two degrees of freedom) ellipses of (pp, pv, vv)s."""
    cache: dict[tuple, np.ndarray] = {}  # the law is the same over most steps
    out = []
    for c in covs:
        key = tuple(c)
        if key not in cache:
            cache[key] = marks.ellipse_strip(_matrix(c), ELLIPSE_SCALE)
        out.append(cache[key])
    return np.stack(out)


def log_error_plane(log, replay, plane: ErrorPlane) -> None:
    """One obstacle axis's (e_p, e_v) plane: the true law, the reports, each interface's
    covariance and the error samples, step by step, and its axes."""
    _log_plane_axes(log, plane)
    k, dt = plane.key, replay.dt
    laws = plane_steps(replay, plane)
    n = len(laws)
    index = _rows(n, dt)
    true = _ellipses([law.true_cov for law in laws])
    for entity, radius, color, order in (
        (f"errors/true_covariance/{k}", 0.8 / plane.ppu, TRUTH, 8.0),
        (f"errors/true_covariance/{k}/edge", 1.6 / plane.ppu, (0, 0, 0), 7.9),  # over a line
    ):
        log.send_columns(
            entity,
            indexes=index,
            columns=rr.LineStrips2D.columns(
                strips=true,
                colors=packed(color, n),
                radii=np.full(n, radius, np.float32),
                draw_order=np.full(n, order, np.float32),
            ),
        )
    reported = _ellipses([(law.sigma_p**2, 0.0, law.sigma_v**2) for law in laws])
    dash = 6.0 / plane.ppu
    cache: dict[bytes, list] = {}
    dashes = [cache.setdefault(strip.tobytes(), dashed(strip, dash)) for strip in reported]
    _send_strip_rows(log, f"errors/reported/{k}", index, dashes, 1.6 / plane.ppu, 6.0)
    for j, (name, run) in enumerate(replay.runs.items()):
        covs = np.array(
            [s.obstacles[plane.obstacle].pipeline.axes[plane.axis].assumed_cov for s in run.steps]
        )
        drawn = np.isfinite(covs).all(axis=1)
        if not drawn.any():
            continue  # an empirical law composes no covariance: nothing to draw
        m = len(run.steps)
        log.send_columns(
            f"errors/{entity_name(name)}/covariance/{k}",
            indexes=_rows(m, dt),
            columns=[
                *rr.LineStrips2D.columns(strips=_ellipses(covs[drawn])).partition(
                    drawn.astype(np.int32)
                ),
                *rr.LineStrips2D.columns(
                    colors=packed(interface_color(name, j), m),
                    radii=np.full(m, 1.2 / plane.ppu, np.float32),
                    draw_order=np.full(m, 4.0 + 0.1 * j, np.float32),
                ),
            ],
        )
    _log_samples(log, replay, plane, index)


def dashed(strip: np.ndarray, dash: float, points: int = 4) -> list[np.ndarray]:
    """A closed outline cut into dashes of arc length `dash`, as far apart, each a short
    strip of `points` points that follows the curve."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(strip, axis=0).T))])
    out = []
    for start in np.arange(0.0, arc[-1], 2.0 * dash):
        s = np.linspace(start, min(start + dash, arc[-1]), points)
        out.append(
            np.column_stack([np.interp(s, arc, strip[:, 0]), np.interp(s, arc, strip[:, 1])])
        )
    return out


def _log_samples(log, replay, plane: ErrorPlane, index) -> None:
    longest = max(replay.runs.values(), key=lambda run: len(run.steps))
    a = 2 * plane.axis
    e = np.array([s.obstacles[plane.obstacle].errors[a : a + 2] for s in longest.steps])
    n = len(e)
    log.send_columns(
        f"errors/sample/{plane.key}",
        indexes=index,
        columns=rr.Points2D.columns(
            positions=e,
            colors=packed(TRUTH, n),
            radii=np.full(n, 4.0 / plane.ppu, np.float32),
            draw_order=np.full(n, 9.0, np.float32),
        ),
    )
    history = np.concatenate([e[: k + 1] for k in range(n)])
    log.send_columns(
        f"errors/history/{plane.key}",
        indexes=index,
        columns=[
            *rr.Points2D.columns(positions=history).partition(np.arange(1, n + 1)),
            *rr.Points2D.columns(
                colors=packed(HISTORY, n),
                radii=np.full(n, 1.5 / plane.ppu, np.float32),
                draw_order=np.full(n, 5.0, np.float32),
            ),
        ],
    )


def _log_plane_axes(log, plane: ErrorPlane) -> None:
    """The data box, the zero lines, a grid, tick labels and the axes' names."""
    (ex, ey), ppu = plane.box, plane.ppu
    axes, labels = marks.error_plane_axes(ex, ey, ppu, line=0.5 / ppu, grid=0.25 / ppu)
    log.log(f"errors/axes/{plane.key}", axes, labels, static=True)


def log_covariance_series(log, replay, plane: ErrorPlane) -> None:
    """sigma_p, sigma_v and rho per step: the true law's as lines, the filter's as points."""
    laws = plane_steps(replay, plane)
    n = len(laws)
    index = _rows(n, replay.dt)
    values = {
        "sigma_p": [law.sigma_p for law in laws],
        "sigma_v": [law.sigma_v for law in laws],
        "rho": [law.rho for law in laws],
    }
    for key, name, color, _ in SERIES:
        log.send_columns(
            f"covariance/{plane.key}/true/{key}",
            indexes=index,
            columns=[
                *rr.Scalars.columns(scalars=np.array(values[key])),
                *rr.SeriesLines.columns(
                    colors=packed(color, n),
                    names=[f"{name} true"] * n,
                    widths=np.full(n, 2.0, np.float32),
                ),
            ],
        )
    if any(law.filter_cov is None for law in laws):
        return
    p = np.array([law.filter_cov for law in laws])
    values = {
        "sigma_p": np.sqrt(p[:, 0]),
        "sigma_v": np.sqrt(p[:, 2]),
        "rho": np.array([law.filter_rho for law in laws]),
    }
    names = {"sigma_p": "sqrt P_pp", "sigma_v": "sqrt P_vv", "rho": "rho of P"}
    for key, _, color, marker in SERIES:
        log.send_columns(
            f"covariance/{plane.key}/filter/{key}",
            indexes=index,
            columns=[
                *rr.Scalars.columns(scalars=values[key]),
                *rr.SeriesPoints.columns(
                    colors=packed(color, n),
                    names=[f"filter {names[key]}"] * n,
                    markers=[marker] * n,
                    marker_sizes=np.full(n, 2.5, np.float32),
                ),
            ],
        )


def log_regime_switches(log, replay, view: SceneView) -> None:
    """Each regime switch within the recording's steps: a line in the decision log and a
    vertical line on the risk plot and on its obstacle's covariance plots."""
    switches = shown_switches(replay)
    risk = (RISK_FLOOR - 0.15, math.log10(1.0 / replay.alpha) + 0.15)
    for i in sorted({s.obstacle for s in switches}):
        mine = [s for s in switches if s.obstacle == i]
        steps = np.array([s.step for s in mine])
        log.send_columns(
            f"log/regime/{i + 1}",
            indexes=step_index(steps, np.round(steps * replay.dt, 9)),
            columns=rr.TextLog.columns(text=[s.text for s in mine], level=["INFO"] * len(mine)),
        )
        planes = [p for p in view.planes if p.obstacle == i]
        lines = [("risk", risk)]
        if planes:
            lines.append(
                ("covariance", (min(p.series[0] for p in planes), max(p.series[1] for p in planes)))
            )
        for s in mine:
            name = f"regime {s.previous} -> {s.name} (obstacle {i + 1}, step {s.step})"
            for parent, (lo, hi) in lines:
                entity = f"{parent}/regime/{i + 1}/{s.step}"
                log.send_columns(
                    entity,
                    indexes=step_index([s.step] * 2, [round(s.step * replay.dt, 9)] * 2),
                    columns=[
                        *rr.Scalars.columns(scalars=np.array([lo, hi])),
                        *rr.SeriesLines.columns(
                            colors=packed(REGIME, 2),
                            names=[name] * 2,
                            widths=np.full(2, 1.5, np.float32),
                        ),
                    ],
                )
