"""The columns of each command's table for people (the JSON and CSV hold every value)."""

from __future__ import annotations

from sim.io.formats import Column, fixed, percent


def maybe(render, value) -> str:
    """Render a value that may be undefined (None or NaN) as 'n/a'."""
    if value is None or value != value:
        return "n/a"
    return render(value)


def openloop_columns(config) -> list[Column]:
    cols: list[Column] = [("rho", lambda r: f"{r['rho']:+.2f}")]
    if len(config.horizon) > 1:
        cols.append(("h [s]", lambda r: f"{r['horizon']:g}"))
    scene = getattr(config, "scene", "")
    if scene:
        cols.append(("obstacle", lambda r: r["obstacle"]))
    cols += [
        ("interface", lambda r: r["interface"]),
        ("pos cov95", lambda r: percent(r["component_coverage"]["position"])),
        ("vel cov95", lambda r: percent(r["component_coverage"]["velocity"])),
    ]
    for lv in config.levels:
        cols.append((f"cov@{lv}", lambda r, lv=lv: percent(r["coverage"][lv])))
    cols.append(
        (
            f"analytic@{config.levels[-1]}",
            lambda r: maybe(percent, r["analytic_coverage"][config.levels[-1]]),
        )
    )
    cols += [
        ("NLL", lambda r: maybe(fixed(3), r["nll"])),
        ("Brier", lambda r: fixed(3)(r["brier"])),
        ("ECE", lambda r: fixed(3)(r["ece"])),
    ]
    if scene:
        level = f"{config.ellipse_level:g}"
        cols += [
            (f"2D cov@{level}", lambda r: percent(r["ellipse_coverage"])),
            (f"2D analytic@{level}", lambda r: maybe(percent, r["ellipse_analytic"])),
            ("region", lambda r: f"{r['region']} rank {r['region_rank']}"),
        ]
    return cols


CALIBRATION_COLUMNS: list[Column] = [
    ("rho", lambda r: f"{r['rho']:+.2f}"),
    ("n_cal", lambda r: r["n_cal"]),
    ("reps", lambda r: r["reps"]),
    ("within tol", lambda r: percent(r["fraction_within_tolerance"])),
    # null for a non-Gaussian law, where Eq. 5 does not hold
    ("analytic 5%", lambda r: maybe(percent, r["analytic_coverage_quantiles"]["0.05"])),
    ("analytic 50%", lambda r: maybe(percent, r["analytic_coverage_quantiles"]["0.5"])),
    ("analytic 95%", lambda r: maybe(percent, r["analytic_coverage_quantiles"]["0.95"])),
    ("test 5%", lambda r: percent(r["test_coverage_quantiles"]["0.05"])),
    ("test 50%", lambda r: percent(r["test_coverage_quantiles"]["0.5"])),
    ("test 95%", lambda r: percent(r["test_coverage_quantiles"]["0.95"])),
]


CLOSEDLOOP_COLUMNS: list[Column] = [
    ("rho", lambda r: f"{r['rho']:+.2f}"),
    ("interface", lambda r: r["interface"]),
    ("alpha", lambda r: f"{r['alpha']:g}"),
    ("trials", lambda r: r["trials"]),
    ("coll/10k", lambda r: fixed(1)(r["collisions_per_10k"])),
    ("±se", lambda r: fixed(1)(r["collisions_per_10k_se"])),
    ("swept/10k", lambda r: fixed(1)(r["swept_collisions_per_10k"])),
    ("stop steps", lambda r: fixed(2)(r["mean_stop_steps"])),
    ("±se ", lambda r: fixed(2)(r["mean_stop_steps_se"])),
    ("time [s]", lambda r: fixed(2)(r["mean_completion_time_s"])),
    ("timeouts", lambda r: r["timeouts"]),
]


STEP_KEYS = (
    "step",
    "t",
    "robot_x",
    "obstacle_y",
    "y_hat",
    "v_hat",
    "tau",
    "pred_mean",
    "pred_std",
    "risk",
    "go",
)


TRIAL_COLUMNS: list[Column] = [
    ("step", lambda r: r["step"]),
    ("t [s]", lambda r: f"{r['t']:.1f}"),
    ("robot x", lambda r: f"{r['robot_x']:+.2f}"),
    ("obst y", lambda r: f"{r['obstacle_y']:+.3f}"),
    ("y_hat", lambda r: f"{r['y_hat']:+.3f}"),
    ("v_hat", lambda r: f"{r['v_hat']:+.3f}"),
    ("tau [s]", lambda r: f"{r['tau']:.2f}"),
    ("pred mean", lambda r: f"{r['pred_mean']:+.3f}"),
    ("pred std", lambda r: f"{r['pred_std']:.3f}"),
    ("risk", lambda r: f"{r['risk']:.4f}"),
    ("decision", lambda r: "go" if r["go"] else "STOP"),
]


OBSTACLE_COLUMNS: list[Column] = [
    ("rho", lambda r: f"{r['rho']:+.2f}"),
    ("interface", lambda r: r["interface"]),
    ("alpha", lambda r: f"{r['alpha']:g}"),
    ("combine", lambda r: r["combine"]),
    ("hits by obstacle", lambda r: " ".join(str(c) for c in r["obstacle_collisions"])),
    ("first hit by obstacle", lambda r: " ".join(str(c) for c in r["first_obstacle_hit"])),
    ("collision rate", lambda r: maybe(percent, r["collision_rate"])),
    ("mean go risk", lambda r: maybe(percent, r["mean_go_risk"])),
]
