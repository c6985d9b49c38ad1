"""The compiled batch engine: the batch engine's step rule in compiled code, block by block.

Which path runs when (`sim.engines.run.run_batch`, engine "batch"):

- A condition runs here when its rule and world are what the kernel implements
  (`compiled_table`, the one capability check): the `CrossingScenario` itself, the
  paper's Gaussian error law (`GaussianErrorLaw`, any rho, |rho| = 1 included), errors
  fresh or AR(1) across steps (`TemporalDependence`), the `CrossingController`, and an
  interface for which `sim.engines.gotable.go_table` gives a table (every Gaussian
  interface, and the conformal one). Any other condition (other marginals or copulas, an
  interface without a table, a subclass of any of these) runs
  `sim.engines.batch.run_chunk`, the NumPy statement of the rule, which stays the
  reference. An interface of a plug-in runs here only when its class declares the
  capability (`Interface.compiles`) and a block of `EQUALITY_TRIALS` trials gives the
  same outcomes here as in NumPy, the equality the tests check for the built-ins
  (`equal_to_numpy`); else its condition runs in NumPy. The pymunk world always runs
  through `sim.engines.step.run_trials`.
- Small batches run in NumPy too: importing numba and loading the compiled kernel costs
  about half a second, more than the NumPy path needs for `COMPILE_WORTH` trial-conditions.

Why it is exact: the kernel (`sim.engines.kernel`) performs the NumPy path's IEEE operations
in the same order on the same values, and takes each go/stop decision from the rule's
`GoTable` (`sim.engines.gotable`), whose decisions equal `plan`'s where it gives them;
where it does not (a Gaussian risk within 2e-12 of alpha, about once in 1e10 decisions,
or a non-finite mean), the trial is run again from its start by `run_chunk`. A trial
depends on nothing but its own draws, so the outcomes equal the NumPy path's trial by
trial (the tests compare them over many parameter points).

Trials are processed one block of `TRIAL_BLOCK` at a time, every condition of the batch on
the block while its normals are in cache, and the block draws only the steps its trials
still need, with NumPy's generator and algorithm compiled (`sim.engines.normals`: the same
numbers, drawn about 2.5 times as fast). Blocks are independent, so they run on `threads`
threads (numba releases the GIL); the thread count never changes a number.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from estimators.interfaces import INTERFACES
from estimators.laws import GaussianErrorLaw, TemporalDependence
from planners.crossing import CrossingController, time_to_crossing
from sim.engines.batch import ArrayPhysics, run_chunk
from sim.engines.gotable import GAUSSIAN, GoTable, go_table
from sim.engines.step import StepRule, run_trials
from sim.model.outcomes import NO_COLLISION, TrialOutcomes
from sim.model.randomness import DEFAULT_SEED, TRIAL_BLOCK, TrialDraws
from sim.model.scenario import CrossingScenario

COMPILE_WORTH = 200_000  # trial-conditions from which loading the kernel pays [trials]
EQUALITY_TRIALS = 4 * TRIAL_BLOCK  # a plug-in's trials compared with NumPy before it runs here
MORE_STEPS = 8  # steps drawn and run at a time once the first trials may end [steps]


def available_threads() -> int:
    """Threads of the engine: $COMPOSIM_THREADS, else the CPUs this process may use."""
    text = os.environ.get("COMPOSIM_THREADS", "").strip()
    if text:
        try:
            return max(1, int(text))
        except ValueError:
            raise ValueError(f"COMPOSIM_THREADS must be an integer, got '{text}'") from None
    return max(1, len(os.sched_getaffinity(0)))


def robot_positions(scenario: CrossingScenario) -> np.ndarray:
    """Robot x after 0, 1, 2, ... moves, as `ArrayPhysics` computes it, to one move past the
    goal (or to max_steps + 1 moves when the goal is out of reach) [m]."""
    x = [float(scenario.robot_start_x)]
    while not scenario.reached_goal(x[-1]) and len(x) <= scenario.max_steps:
        x.append(x[-1] + scenario.step_length)
    x.append(x[-1] + scenario.step_length)
    return np.array(x)


def compiled_table(rule: StepRule, scenario: CrossingScenario) -> GoTable | None:
    """The go/stop table of a rule the kernel implements in this world, else None.

    This is the kernel's one capability check. The kernel implements exactly:

    - the world of `CrossingScenario` itself: its box rule (`overlaps`), its goal test, the
      swept test of `sim.model.collision` on its geometry, a finite positive step length
      and at least one step;
    - the paper's Gaussian error law (`GaussianErrorLaw`, any rho, |rho| = 1 included);
    - errors fresh or AR(1) across steps (`TemporalDependence`);
    - the go/stop rule of `CrossingController`;
    - an interface for which `go_table` gives a table (the base Gaussian prediction, and
      the conformal empirical law).

    Classes are matched exactly: a subclass may change any method the kernel writes out
    (a scenario's `overlaps`, a law's map of the normals, a controller's `plan`), so it is
    refused and its condition runs the NumPy path.
    """
    if type(scenario) is not CrossingScenario:
        return None
    step = scenario.step_length
    if not (np.isfinite(step) and step > 0 and scenario.max_steps >= 1):
        return None
    if type(rule.law) is not GaussianErrorLaw or type(rule.temporal) is not TemporalDependence:
        return None
    if type(rule.controller) is not CrossingController:
        return None
    x = robot_positions(scenario)
    if INTERFACES.is_foreign(type(rule.interface)) and not _plugin_may_compile(rule, x):
        return None
    return go_table(rule.controller, rule.interface, x)


def _plugin_may_compile(rule: StepRule, robot_x: np.ndarray) -> bool:
    """A plug-in's interface declares the capability, and its variances at every horizon
    the table holds are finite and non-negative (else the NumPy path reports the step)."""
    if not getattr(type(rule.interface), "compiles", False):
        return False
    tau = np.unique(time_to_crossing(robot_x, rule.controller.speed))
    try:
        variance = np.asarray(rule.interface.composed_variance(tau), dtype=float)
    except Exception:  # the NumPy path raises it at the step, naming the plug-in
        return False
    return variance.shape == tau.shape and bool(np.all(np.isfinite(variance) & (variance >= 0)))


_EQUAL: dict[tuple, bool] = {}  # equal_to_numpy's verdicts in this process


def _equal(rule: StepRule, scenario: CrossingScenario) -> bool:
    """`equal_to_numpy`, once per process for a rule's interface class, reports, law,
    planner and world (a sweep builds the same rule for each of its tasks)."""
    i = rule.interface
    key = (type(i), i.reports, rule.law, rule.controller, rule.temporal, scenario)
    if key not in _EQUAL:
        _EQUAL[key] = equal_to_numpy(rule, scenario)
    return _EQUAL[key]


def equal_to_numpy(rule: StepRule, scenario: CrossingScenario, seed: int = DEFAULT_SEED) -> bool:
    """Whether the kernel gives `rule` the NumPy path's outcomes on `EQUALITY_TRIALS`
    trials of `seed`, field by field (the test a plug-in passes before it runs compiled)."""
    compiled = CompiledConditions([rule], scenario, threads=1, trusted=True)
    if not compiled.fast:
        return False
    [fast] = compiled(TrialDraws(seed, 0, EQUALITY_TRIALS, scenario))
    reference = run_chunk(TrialDraws(seed, 0, EQUALITY_TRIALS, scenario), rule, scenario)
    return all(np.array_equal(a, b) for a, b in zip(_fields(fast), _fields(reference), strict=True))


class CompiledConditions:
    """The compiled engine for a set of conditions: call it with a chunk's draws.

    Args:
        rules: The step rule of each condition.
        scenario: The crossing scenario.
        threads: Threads over blocks (default `available_threads()`).
        compiled: Whether eligible conditions run compiled (False: every condition runs
            in NumPy).
        trusted: Skip the equality test of plug-ins (the test itself runs so).
    """

    def __init__(
        self,
        rules: list[StepRule],
        scenario: CrossingScenario,
        threads: int | None = None,
        compiled: bool = True,
        trusted: bool = False,
    ) -> None:
        self.rules, self.scenario = list(rules), scenario
        self.threads = available_threads() if threads is None else max(1, int(threads))
        tables = [compiled_table(r, scenario) if compiled else None for r in self.rules]
        if not trusted:  # a foreign interface runs here only once it equals NumPy
            tables = [
                None if t is None or (INTERFACES.is_foreign(type(r.interface))
                                      and not _equal(r, scenario)) else t
                for t, r in zip(tables, self.rules, strict=True)
            ]  # fmt: skip
        self.fast = [i for i, t in enumerate(tables) if t is not None]
        self.general = [i for i, t in enumerate(tables) if t is None]
        if self.fast:
            # numba: imported only when a condition runs here
            from sim.engines import kernel, normals

            self._kernel = kernel.advance_block
            self._fill = normals.fill_standard_normal
            self._pack([tables[i] for i in self.fast], [self.rules[i] for i in self.fast])

    def _pack(self, tables: list[GoTable], rules: list[StepRule]) -> None:
        """The tables and laws of the compiled conditions as the kernel's arrays."""
        scenario = self.scenario
        self.robot_x = robot_positions(scenario)
        self.reached = np.asarray(scenario.reached_goal(self.robot_x), dtype=bool)
        self.first_steps = int(np.argmax(self.reached)) if self.reached.any() else 0
        empirical = [t for t in tables if t.kind != GAUSSIAN]
        shapes = {t.errors.shape for t in empirical}
        if len(shapes) > 1:  # tables of different sizes: one array holds one size
            raise ValueError("conformal tables of different shapes in one batch")
        index, e = np.zeros(len(tables), dtype=np.int64), 0
        for c, t in enumerate(tables):
            if t.kind != GAUSSIAN:
                index[c], e = e, e + 1
        self.tables = dict(
            kind=np.array([t.kind for t in tables], dtype=np.int64),
            commit=np.stack([t.commit for t in tables]),
            tau=np.stack([t.tau for t in tables]),
            stop_below=np.stack([t.stop_below for t in tables]),
            go_above=np.stack([t.go_above for t in tables]),
            error_index=index,
            error_row=np.stack([t.error_row.astype(np.int64) for t in tables]),
            errors=(
                np.ascontiguousarray(np.stack([t.errors for t in empirical]))
                if empirical
                else np.zeros((1, 1, 1))
            ),
            alpha=np.array([t.alpha for t in tables], dtype=float),
            radius=float(tables[0].radius),
        )
        if len({t.radius for t in tables}) > 1:
            raise ValueError("conditions of one batch share the conflict radius")
        phis = {r.temporal.phi for r in rules}
        if len(phis) > 1:
            raise ValueError("conditions of one batch share the temporal dependence")
        phi = float(rules[0].temporal.phi)
        self.law = dict(
            sigma_p=np.array([r.law.sigma_p for r in rules], dtype=float),
            sigma_v=np.array([r.law.sigma_v for r in rules], dtype=float),
            rho=np.array([r.law.rho for r in rules], dtype=float),
            rho_c=np.array([np.sqrt(1.0 - r.law.rho * r.law.rho) for r in rules], dtype=float),
            phi=phi,
            phi_c=float(np.sqrt(1.0 - phi * phi)),
        )

    def __call__(self, draws: TrialDraws) -> list[TrialOutcomes]:
        """Every trial of `draws` under every condition, in the order of `rules`.

        Each block's normals are released once its trials have run: `draws` gives no
        normals afterwards.
        """
        out: list[TrialOutcomes | None] = [None] * len(self.rules)
        for i in self.general:
            out[i] = run_chunk(draws, self.rules[i], self.scenario)
        if self.fast:
            n = draws.n_trials
            fields = _outcome_arrays(len(self.fast), n, self.scenario.max_steps)
            blocks = range(len(draws.blocks))
            if self.threads > 1 and len(draws.blocks) > 1:
                with ThreadPoolExecutor(min(self.threads, len(draws.blocks))) as pool:
                    list(pool.map(lambda b: self._run_block(draws, b, fields), blocks))
            else:
                for b in blocks:
                    self._run_block(draws, b, fields)
            for c, i in enumerate(self.fast):
                out[i] = TrialOutcomes(*(f[c] for f in fields))
        return out

    def _run_block(self, draws: TrialDraws, b: int, fields) -> None:
        """Run the trials of block b under every compiled condition into `fields`."""
        i0, i1 = draws.block_range(b)
        n, conditions = i1 - i0, len(self.fast)
        if n <= 0:
            return
        scenario = self.scenario
        y = np.empty((conditions, n))
        y[:] = draws.obstacle_y0[i0:i1]
        v = np.ascontiguousarray(draws.obstacle_speed[i0:i1], dtype=float)
        dy = v * scenario.dt  # as ArrayPhysics: the obstacle's displacement per step [m]
        state = dict(
            y=y,
            moves=np.zeros((conditions, n), dtype=np.int64),
            stops=np.zeros((conditions, n), dtype=np.int64),
            status=np.zeros((conditions, n), dtype=np.int8),
            collided=np.zeros((conditions, n), dtype=bool),
            swept=np.zeros((conditions, n), dtype=bool),
            first=np.full((conditions, n), NO_COLLISION, dtype=np.int64),
            steps=np.full((conditions, n), scenario.max_steps, dtype=np.int64),
            latent=np.zeros((conditions, 2, n)),
        )
        t, law = self.tables, self.law
        w = float(scenario.collision_half_width)
        j0 = draws.offset + i0 - b * TRIAL_BLOCK
        normals = draws.blocks[b]
        k0, k1 = 0, min(self.first_steps + MORE_STEPS, scenario.max_steps)
        while True:
            running = self._kernel(
                normals.upto(k1, self._fill), j0, k0, k1,
                self.robot_x, self.reached,
                t["kind"], t["commit"], t["tau"], t["stop_below"], t["go_above"],
                t["error_index"], t["error_row"], t["errors"],
                t["alpha"], t["radius"],
                law["sigma_p"], law["sigma_v"], law["rho"], law["rho_c"], law["phi"],
                law["phi_c"],
                w, w + abs(scenario.step_length),
                v, dy,
                state["y"], state["moves"], state["stops"], state["status"],
                state["collided"], state["swept"], state["first"], state["steps"],
                state["latent"],
            )  # fmt: skip
            if running == 0 or k1 >= scenario.max_steps:
                break
            k0, k1 = k1, min(k1 + MORE_STEPS, scenario.max_steps)
        collided, swept, first, stop_steps, steps, timed_out = fields
        status = state["status"]
        sl = slice(i0, i1)
        collided[:, sl] = state["collided"]
        swept[:, sl] = state["swept"]
        first[:, sl] = state["first"]
        stop_steps[:, sl] = state["stops"]
        steps[:, sl] = state["steps"]
        timed_out[:, sl] = status == 0  # RUNNING after max_steps
        for c in np.flatnonzero((status == 2).any(axis=1)):  # UNDECIDED: the NumPy path
            trials = i0 + np.flatnonzero(status[c] == 2)
            redo = run_subset(draws, trials, self.rules[self.fast[c]], scenario)
            for f, value in zip(fields, _fields(redo), strict=True):
                f[c, trials] = value
        # every condition is done with this block: its buffer serves the next one (fresh
        # memory would cost a page fault per 4 KiB)
        normals.release()


def _outcome_arrays(conditions: int, n: int, max_steps: int):
    shape = (conditions, n)
    return (
        np.zeros(shape, dtype=bool),
        np.zeros(shape, dtype=bool),
        np.full(shape, NO_COLLISION, dtype=np.int32),
        np.zeros(shape, dtype=np.int32),
        np.full(shape, max_steps, dtype=np.int32),
        np.zeros(shape, dtype=bool),
    )


def _fields(o: TrialOutcomes):
    return o.collided, o.swept_collided, o.first_collision_step, o.stop_steps, o.steps, o.timed_out


class SubsetDraws:
    """The draws of some trials of a `TrialDraws` (sorted indices into its range)."""

    def __init__(self, draws: TrialDraws, trials: np.ndarray) -> None:
        self.draws, self.trials = draws, np.asarray(trials)
        self.n_trials = int(self.trials.size)
        self.obstacle_y0 = draws.obstacle_y0[self.trials]
        self.obstacle_speed = draws.obstacle_speed[self.trials]

    def normals(self, step: int, trials: np.ndarray | None = None) -> np.ndarray:
        return self.draws.normals(step, self.trials if trials is None else self.trials[trials])


def run_subset(draws: TrialDraws, trials: np.ndarray, rule: StepRule, scenario) -> TrialOutcomes:
    """Trials `trials` of `draws` alone, through the NumPy path (`run_trials`)."""
    subset = SubsetDraws(draws, trials)
    physics = ArrayPhysics(scenario, subset.obstacle_y0, subset.obstacle_speed)
    return run_trials(subset, rule, physics, scenario)
