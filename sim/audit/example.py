"""The synthetic example log of `composim audit --example`: a known dependence by regime."""

from __future__ import annotations

import contextlib
import math
import os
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


# The seed an example log was written with, kept beside its bytes (an extended attribute,
# where the file system has them) so that --force can regenerate those bytes to compare.
SEED_ATTRIBUTE = "user.composim.example-seed"
EXAMPLE_MAX_BYTES = 4 << 20  # an example log has about 0.5 MB [bytes]


def recorded_seed(path: Path) -> int | None:
    """The seed recorded with an example log composim wrote at `path`, else None."""
    try:
        value = os.getxattr(path, SEED_ATTRIBUTE, follow_symlinks=False)
    except (OSError, AttributeError):  # no attribute, none on this file system, no xattrs
        return None
    text = value.decode("ascii", "replace")
    return int(text) if text.isdigit() and len(text) <= 19 else None


def is_example_log(path: Path, seeds: tuple[int, ...] = (DEFAULT_SEED,)) -> bool:
    """Whether `path` holds, byte for byte, the example log composim writes for the seed
    recorded with it or one of `seeds`. A log of the example's columns that is not
    exactly one of those (a user's own, or an example edited since) is not composim's."""
    from sim.io.ownership import read_regular

    data = read_regular(path, EXAMPLE_MAX_BYTES)
    if data is None or not data.startswith((EXAMPLE_HEADER + "\n").encode("ascii")):
        return False
    recorded = recorded_seed(path)
    candidates = dict.fromkeys(([recorded] if recorded is not None else []) + list(seeds))
    return any(data == example_log_text(seed).encode("ascii") for seed in candidates)


def write_example_log(path: Path, seed: int = DEFAULT_SEED, force: bool = False) -> Path:
    """Write `example_log_text(seed)` to `path` atomically, its seed recorded with it.

    An existing file is replaced only with `force` and only if it is empty or composim's
    example log, byte for byte (`is_example_log`: for the seed recorded with it, this
    `seed` or the default one); never a link, a directory, a device or a FIFO. A path the
    system cannot write is refused in one line before anything is written.

    Raises:
        UsageError: one line; `path` is left as it was.
    """
    from sim.io.ownership import check_output_file
    from sim.io.rundir import replacing

    path = Path(path)
    seeds = f"seed {seed}" + (f" or {DEFAULT_SEED} (the default)" if seed != DEFAULT_SEED else "")
    check_output_file(
        path,
        force=force,
        what="example log",
        option="--example",
        ours=lambda p: is_example_log(p, (seed, DEFAULT_SEED)),
        unlike=f"not, byte for byte, the example log of the seed recorded with it or of {seeds}",
    )
    data = example_log_text(seed).encode("ascii")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with replacing(path) as (fd, _), os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            with contextlib.suppress(OSError):  # a file system without them: no record
                os.setxattr(f.fileno(), SEED_ATTRIBUTE, str(seed).encode("ascii"))
            os.fsync(f.fileno())
    except UsageError:
        raise
    except OSError as exc:
        raise UsageError(f"--example: cannot write '{path}' ({exc.strerror})") from None
    return path
