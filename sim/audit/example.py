"""The synthetic example log of `composim audit --example`: a known dependence by regime."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sim.errors import UsageError
from sim.model.randomness import DEFAULT_SEED, Stream, generator

EXAMPLE_REGIMES = {"clear": 0.1, "rain": 0.8}  # regime -> error correlation rho
EXAMPLE_EPISODES = ("clear", "clear", "rain", "clear", "rain", "clear") * 2
EXAMPLE_EPISODE_ROWS = 500  # rows per episode [rows]
EXAMPLE_DT = 0.1  # time between synchronised samples [s]
EXAMPLE_HEADER = "t_s,regime,p,v,p_hat,v_hat,e_p,e_v,sigma_p,sigma_v"  # its first line


def example_log_text(seed: int = DEFAULT_SEED) -> str:
    """A synthetic residual log (CSV) with a known correlation in two regimes.

    Twelve episodes of 500 rows, 4,000 "clear" (rho = 0.1) and 2,000 "rain" (rho = 0.8).
    Each row's modules report sigma_p ~ U[0.2, 0.4] m and sigma_v ~ U[0.15, 0.25] m/s
    (both 1.5 times larger in rain) and their errors are drawn with exactly those sigmas:
    e_p = sigma_p z1, e_v = sigma_v (rho z1 + sqrt(1 - rho^2) z2), so each module is
    calibrated on its own. Truth: an obstacle at p = -4 + v t with v ~ U[0.5, 1.0] m/s per
    episode; p_hat = p + e_p, v_hat = v + e_v.
    """
    rng = generator(seed, Stream.AUDIT_EXAMPLE)
    m = EXAMPLE_EPISODE_ROWS
    lines = [EXAMPLE_HEADER]
    for episode, regime in enumerate(EXAMPLE_EPISODES):
        rho = EXAMPLE_REGIMES[regime]
        scale = 1.5 if regime == "rain" else 1.0
        sigma_p = scale * rng.uniform(0.2, 0.4, m)
        sigma_v = scale * rng.uniform(0.15, 0.25, m)
        z = rng.standard_normal((2, m))
        e_p = sigma_p * z[0]
        e_v = sigma_v * (rho * z[0] + math.sqrt(1.0 - rho * rho) * z[1])
        speed = rng.uniform(0.5, 1.0)
        t = (episode * m + np.arange(m)) * EXAMPLE_DT
        p = -4.0 + speed * (np.arange(m) * EXAMPLE_DT)
        for i in range(m):
            lines.append(
                f"{t[i]:.1f},{regime},{p[i]:.6f},{speed:.6f},{p[i] + e_p[i]:.6f},"
                f"{speed + e_v[i]:.6f},{e_p[i]:.6f},{e_v[i]:.6f},{sigma_p[i]:.6f},"
                f"{sigma_v[i]:.6f}"
            )
    return "\n".join(lines) + "\n"


def write_example_log(path: Path, seed: int = DEFAULT_SEED, force: bool = False) -> Path:
    """Write `example_log_text(seed)` to `path` atomically.

    An existing file is replaced only with `force` and only if it is an example log (its
    header) or empty; never a link, a directory, a device or a FIFO.

    Raises:
        UsageError: one line; `path` is left as it was.
    """
    from sim.io.ownership import check_output_file
    from sim.io.rundir import atomic_write_text

    path = Path(path)
    signature = (EXAMPLE_HEADER + "\n").encode("ascii")
    check_output_file(
        path, force=force, what="example log", option="--example", signature=signature
    )
    try:
        atomic_write_text(path, example_log_text(seed))
    except UsageError:
        raise
    except OSError as exc:
        raise UsageError(f"--example: cannot write '{path}' ({exc.strerror})") from None
    return path
