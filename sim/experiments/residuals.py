"""Residual logs of the closed loop (SPEC section 11): `closedloop --log-residuals PATH`.

A residual log holds one row per rho, trial, step and obstacle, in the form `composim
audit` reads, so that the audit of a simulated pipeline is one command:

    composim closedloop --scene kalman-crossing --rho 0 --log-residuals r.csv
    composim audit r.csv --sigmas sigma_p,sigma_v --group-by regime

Columns, in order:

- `rho`: the condition's --rho (a number; it does not act on a pipeline's obstacle);
- `trial`: the global trial index; `step`: k, from 0; `obstacle`: counted from 1, as the
  scene file, the command line and the recordings count them; `regime`: the name of the
  obstacle's values in force at the step (`Obstacle.values_at(k).name`; "base" unless
  the scene names it);
- `e_p, e_v, sigma_p, sigma_v`: the along-lane axis: the position and velocity errors
  (estimate minus truth) [m, m/s] and the standard deviations the modules report at that
  step (a pipeline's exact per-step reports; injected errors' law);
- `e_p_across, e_v_across, sigma_p_across, sigma_v_across`: the across-lane axis, only
  when some obstacle's across axis has errors; missing (an empty CSV cell, a Parquet
  null) for an obstacle whose across axis is exact.

Which steps: the estimators do not depend on the robot, but a trial ends when the robot
arrives, and that depends on the condition. A rho's rows are the steps each trial ran
under the first condition of that rho in the batch (its first interface and alpha), by
the run's own engine. Without --scene the crossing of section 4 is logged through the
scene engine on the scene `crossing` with the command's sigmas, radius and step limit,
which is section 4 bit for bit; the closed loop's rows come from section 4's engine as
without the log.

Rows are sorted by rho (in the order given), trial, step and obstacle. A CSV and a
Parquet log of one run hold the same numbers (CSV floats are written in their shortest
round-trip form). The file is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import json
import os
import stat
from dataclasses import replace
from pathlib import Path

import numpy as np

from sim.errors import UsageError

OPTION = "--log-residuals"
LOG_FORMATS = {".csv": "csv", ".parquet": "parquet"}  # extension -> format
KEY_COLUMNS = ("rho", "trial", "step", "obstacle", "regime")
ALONG_COLUMNS = ("e_p", "e_v", "sigma_p", "sigma_v")
ACROSS_COLUMNS = tuple(f"{c}_across" for c in ALONG_COLUMNS)
METADATA_KEY = b"composim.residual_log"  # a Parquet log's schema metadata: what wrote it
PARQUET_MAGIC = b"PAR1"


def csv_headers() -> tuple[str, str]:
    """The first line of a CSV residual log, without and with the across columns."""
    along = ",".join((*KEY_COLUMNS, *ALONG_COLUMNS))
    return along, along + "," + ",".join(ACROSS_COLUMNS)


def log_format(path: Path) -> str:
    """The format of `path` by its extension, "csv" or "parquet"; else refused in one line."""
    fmt = LOG_FORMATS.get(Path(path).suffix.lower())
    if fmt is None:
        raise UsageError(
            f"{OPTION}: '{path}' must end in .csv or .parquet (the log's format is chosen "
            "by its extension)"
        )
    return fmt


def is_residual_log(path: Path) -> bool:
    """Whether `path` holds a residual log composim wrote, in its extension's format: a
    CSV whose first line is a residual log's header, or a Parquet file whose schema
    metadata names it a residual log."""
    longest = max(len(h) for h in csv_headers()) + 1
    try:
        head = _head(path, longest if log_format(path) == "csv" else len(PARQUET_MAGIC))
    except OSError:
        return False
    if log_format(path) == "csv":
        return head.split(b"\n", 1)[0].decode("utf-8", "replace") in csv_headers()
    if head != PARQUET_MAGIC:
        return False
    try:
        import pyarrow.parquet as pq

        metadata = pq.read_schema(path).metadata or {}
    except Exception:  # not Parquet at all (pyarrow's errors), unreadable
        return False
    return METADATA_KEY in metadata


def _head(path: Path, n: int) -> bytes:
    """The first `n` bytes of a regular file (never through a link, never blocking)."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return b""
        return os.read(fd, n)
    finally:
        os.close(fd)


def check_log_path(text: str | None, *, force: bool, out: str | None = None) -> Path | None:
    """The checked --log-residuals path (refused before any work, in one line), or None.

    A directory, a link, a device or a FIFO is never written over; an existing file only
    with --force and only if it is a residual log composim wrote (`is_residual_log`);
    not inside the run directory of --out (a file its manifest does not list would make
    that directory no longer composim's); a path the system cannot write is refused
    (`sim.io.ownership.check_output_file`).
    """
    if text is None:
        return None
    from sim.io.ownership import check_output_file, check_path

    path = Path(text)
    check_path(path, OPTION, output=True)  # a name too long, a loop of links: one line
    try:
        is_folder = stat.S_ISDIR(os.lstat(path).st_mode)
    except OSError:  # absent, or under a file: check_output_file says which
        is_folder = False
    if is_folder:  # said before the extension: what the path is matters more
        raise UsageError(f"{OPTION}: '{path}' is a directory, not a file")
    log_format(path)
    check_output_file(
        path,
        force=force,
        what="residual log",
        option=OPTION,
        ours=is_residual_log,
        unlike="it is not a residual log of composim's in the format of its extension",
    )
    if out:
        inside = Path(os.path.realpath(path)).is_relative_to(os.path.realpath(out))
        if inside:
            raise UsageError(
                f"{OPTION}: '{path}' lies inside the run directory of --out '{out}'; write "
                "the log outside it"
            )
    return path


# ------------------------------------------------------------------------------ recording


class ResidualRecorder:
    """One condition's residuals, step by step: an observer of `run_scene_batch`.

    Each step's arrays are kept as they come (trial indices, the (n, N, 4) errors); rows
    are made only at the end (`columns`), so the cost is a few array copies per step.
    """

    def __init__(self, scene) -> None:
        self.scene = scene
        self.n_obstacles = scene.n_obstacles
        steps = scene.robot.max_steps
        # regime index per (obstacle, step) into `names`, as Obstacle.values_at(k) gives it
        self.names: list[str] = []
        codes = np.empty((self.n_obstacles, steps), dtype=np.int32)
        for i, o in enumerate(scene.obstacles):
            own = [o.regime, *(r.name for r in o.regimes)]
            local = np.array([self._code(name) for name in own], dtype=np.int32)
            begins = np.array([r.from_step for r in o.regimes], dtype=np.int64)
            codes[i] = local[np.searchsorted(begins, np.arange(steps), side="right")]
        self.regime_codes = codes
        self.sigmas: np.ndarray | None = None  # (axis, obstacle, p/v, step), NaN: exact
        self.noisy_across = np.zeros(self.n_obstacles, dtype=bool)
        self._trials: list[np.ndarray] = []
        self._steps: list[np.ndarray] = []
        self._errors: list[np.ndarray] = []

    def _code(self, name: str) -> int:
        if name not in self.names:
            self.names.append(name)
        return self.names.index(name)

    def _reports(self, rule) -> None:
        """The reported sigmas of every axis and step, from the condition's rule."""
        steps = self.scene.robot.max_steps
        sigmas = np.full((2, self.n_obstacles, 2, steps), np.nan)
        for i, pair in enumerate(rule.axes):
            for a, model in enumerate(pair):
                if model is None:
                    continue
                if model.schedule is not None:  # a pipeline's exact per-step reports
                    sigmas[a, i, 0] = model.schedule.sigma_p
                    sigmas[a, i, 1] = model.schedule.sigma_v
                else:  # injected errors (section 10): the law's, at every step
                    sigmas[a, i, 0] = model.law.sigma_p
                    sigmas[a, i, 1] = model.law.sigma_v
                if a == 1:
                    self.noisy_across[i] = True
        self.sigmas = sigmas

    def __call__(self, step, first: int, rule) -> None:
        if self.sigmas is None:
            self._reports(rule)
        trials = np.asarray(step.trials, dtype=np.int64) + first
        n = trials.size
        errors = np.full((n, self.n_obstacles, 4), np.nan)
        for i, e in enumerate(step.errors):
            for j, x in enumerate(e):
                if x is not None:
                    errors[:, i, j] = x
        self._trials.append(trials)
        self._steps.append(np.full(n, step.k, dtype=np.int64))
        self._errors.append(errors)

    def columns(self) -> dict[str, np.ndarray]:
        """The rows' columns (no rho), sorted by trial, step and obstacle; the across
        columns NaN where the axis is exact; `regime` as codes into `names`."""
        n_obs = self.n_obstacles
        if not self._trials:
            empty = np.empty(0)
            return {
                "trial": empty.astype(np.int64), "step": empty.astype(np.int64),
                "obstacle": empty.astype(np.int64), "regime": empty.astype(np.int32),
                **{c: empty for c in (*ALONG_COLUMNS, *ACROSS_COLUMNS)},
            }  # fmt: skip
        trials = np.concatenate(self._trials)
        steps = np.concatenate(self._steps)
        errors = np.concatenate(self._errors)
        order = np.lexsort((steps, trials))
        trials, steps, errors = trials[order], steps[order], errors[order]
        obstacle = np.tile(np.arange(n_obs, dtype=np.int64), trials.size)
        step = np.repeat(steps, n_obs)
        errors = errors.reshape(-1, 4)
        s = self.sigmas
        return {
            "trial": np.repeat(trials, n_obs),
            "step": step,
            "obstacle": obstacle + 1,
            "regime": self.regime_codes[obstacle, step],
            "e_p": errors[:, 0],
            "e_v": errors[:, 1],
            "sigma_p": s[0, obstacle, 0, step],
            "sigma_v": s[0, obstacle, 1, step],
            "e_p_across": errors[:, 2],
            "e_v_across": errors[:, 3],
            "sigma_p_across": s[1, obstacle, 0, step],
            "sigma_v_across": s[1, obstacle, 1, step],
        }


class ResidualLog:
    """The residual log of one closed-loop batch: a recorder per rho (its first condition).

    `observers(conditions)` gives `run_scene_batch` its observers; `table()` the rows.
    """

    def __init__(self, scene, description: dict | None = None) -> None:
        self.scene = scene
        self.description = description or {}
        self.recorders: dict[float, ResidualRecorder] = {}

    def observers(self, conditions) -> dict[int, ResidualRecorder]:
        """Condition index -> the recorder of its rho, for the first condition of each rho
        (a log filled by several ranges of trials gathers them all)."""
        chosen: dict[int, ResidualRecorder] = {}
        seen: set[float] = set()
        for index, c in enumerate(conditions):
            if c.rho in seen:
                continue
            seen.add(c.rho)
            if c.rho not in self.recorders:
                self.recorders[c.rho] = ResidualRecorder(self.scene)
            chosen[index] = self.recorders[c.rho]
        return chosen

    def table(self):
        """The log as a pyarrow Table (regime dictionary-encoded, exact across axes null)."""
        import pyarrow as pa

        parts = [(rho, r, r.columns()) for rho, r in self.recorders.items()]
        names: list[str] = []
        for _, r, _ in parts:
            names += [n for n in r.names if n not in names]
        across = any(bool(r.noisy_across.any()) for r in self.recorders.values())
        columns: dict[str, list] = {}
        for rho, r, cols in parts:
            remap = np.array([names.index(n) for n in r.names] or [0], dtype=np.int32)
            n = cols["trial"].size
            piece = {
                "rho": np.full(n, rho, dtype=float),
                "trial": cols["trial"],
                "step": cols["step"],
                "obstacle": cols["obstacle"],
                "regime": remap[cols["regime"]],
                **{c: cols[c] for c in ALONG_COLUMNS},
            }
            if across:
                exact = ~r.noisy_across[cols["obstacle"] - 1]
                piece |= {c: (cols[c], exact) for c in ACROSS_COLUMNS}
            for key, value in piece.items():
                columns.setdefault(key, []).append(value)

        def joined(key):
            values = columns[key]
            if isinstance(values[0], tuple):
                data = np.concatenate([v for v, _ in values])
                mask = np.concatenate([m for _, m in values])
                return pa.array(data, type=pa.float64(), mask=mask)
            return np.concatenate(values)

        data = {key: joined(key) for key in columns}
        data["regime"] = pa.DictionaryArray.from_arrays(
            pa.array(data["regime"], type=pa.int32()), pa.array(names, type=pa.string())
        )
        metadata = {METADATA_KEY: json.dumps(self.description, sort_keys=True).encode("utf-8")}
        return pa.table(data).replace_schema_metadata(metadata)


def write_residual_log(path: Path, table) -> Path:
    """Write the table to `path` (CSV or Parquet by its extension) atomically: a temporary
    name beside it, then a rename; on any failure nothing of it is left.

    Raises:
        UsageError: one line (a full or read-only disk, a place that cannot be written).
    """
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    from sim.io.rundir import replacing

    path = Path(path)
    fmt = log_format(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with replacing(path) as (fd, _), os.fdopen(fd, "wb") as f:
            if fmt == "csv":
                header = ",".join(table.column_names)
                f.write((header + "\n").encode("utf-8"))
                if table.num_rows:
                    body = table.set_column(
                        table.schema.get_field_index("regime"),
                        "regime",
                        table.column("regime").cast("string"),
                    )
                    options = pacsv.WriteOptions(include_header=False, quoting_style="none")
                    pacsv.write_csv(body, f, options)
            else:
                pq.write_table(table, f)
            f.flush()
            os.fsync(f.fileno())
    except UsageError:
        raise
    except OSError as exc:
        reason = exc.strerror or str(exc).splitlines()[0]
        raise UsageError(f"{OPTION}: cannot write '{path}' ({reason})") from None
    return path


# ------------------------------------------------------------------------- the crossing


def crossing_scene(config):
    """Section 4's crossing of a closed-loop config as a scene (`CROSSING_SCENE` with the
    config's sigmas, conflict radius and step limit), which runs it bit for bit.

    Raises:
        ValueError: a config whose scenario differs from the paper's other than in its
            step limit (made in Python): no scene is known to equal it.
    """
    from sim.model.scenario import PAPER_SCENARIO
    from sim.model.scene import CROSSING_SCENE

    if replace(config.scenario, max_steps=PAPER_SCENARIO.max_steps) != PAPER_SCENARIO:
        raise ValueError(
            "residual logs of the crossing need the paper's scenario (only max_steps may "
            "differ); give the geometry as a scene (--scene FILE)"
        )
    robot = replace(CROSSING_SCENE.robot, radius=config.radius, max_steps=config.scenario.max_steps)
    obstacle = replace(
        CROSSING_SCENE.obstacles[0],
        sigma_p=(config.sigma_p, 0.0),
        sigma_v=(config.sigma_v, 0.0),
    )
    return replace(CROSSING_SCENE, robot=robot, obstacles=(obstacle,))
