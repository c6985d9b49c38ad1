"""Broken plug-ins: set aside in one line naming their package; the built-ins unharmed.

Each case is a fake distribution written into tmp_path (a ``NAME-0.1.dist-info`` folder
with METADATA and entry_points.txt, and its module) and found through PYTHONPATH by a
composim subprocess; nothing is installed. Asking for a broken plug-in's name ends with
exit status 2 and one line ``composim: error: ...`` naming the package (no traceback),
whether the fault shows when it is loaded or only at a step of a trial; a built-in
command runs as it does without the plug-in, and no built-in is hidden.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import pytest

TIMEOUT_S = 120  # [s] longest a subprocess may run
BUILTIN_RUN = ("closedloop", "--interface", "oracle", "--trials", "200", "--rho", "0")

HEADER = """\
import numpy as np
from estimators.composition import independent_sum_variance
from estimators.interfaces import Interface
from estimators.predictions import GaussianPrediction


class Base(Interface):
    def composed_variance(self, horizon):
        return independent_sum_variance((self.reports.sigma_p, self.reports.sigma_v), horizon)

    def assumed_covariance(self, horizon):
        return np.diag([self.reports.sigma_p**2, self.reports.sigma_v**2])


def late(h):
    # horizons [s] the trials reach but the registry's check (0, 0.5 and 3 s) does not
    return (np.asarray(h) > 1.0) & (np.asarray(h) < 2.5)
"""


@dataclass(frozen=True)
class Fake:
    """A fake distribution: its name, entry points {group: {name: value}} and module."""

    package: str
    entry_points: dict[str, dict[str, str]]
    module: str = ""  # the source of the module `<package with '_'>`
    extra: tuple[Fake, ...] = field(default=())  # more distributions beside it

    @property
    def module_name(self) -> str:
        return self.package.replace("-", "_")


def interface(package: str, name: str, body: str, **kw) -> Fake:
    """A fake distribution of one interface `name`: class Plugin (after HEADER)."""
    module = package.replace("-", "_")
    source = HEADER + "\n\n" + textwrap.dedent(body).replace("NAME", name)
    return Fake(package, {"composim.interfaces": {name: f"{module}:Plugin"}}, source, **kw)


VALID = """
class Plugin(Base):
    kind = "NAME"
"""

CASES: dict[str, Fake] = {
    "import-error": interface(
        "composim-import-error",
        "boom",
        """
        raise ImportError("needs the package 'lidar_magic', which is not installed")
        """,
    ),
    "duplicate": interface(
        "composim-twin-a", "twin", VALID, extra=(interface("composim-twin-b", "twin", VALID),)
    ),
    "abstract": interface(
        "composim-abstract",
        "half",
        """
        class Plugin(Interface):
            kind = "NAME"

            def composed_variance(self, horizon):
                return np.full(np.shape(horizon), 0.1)
        """,
    ),
    "wrong-type": interface(
        "composim-wrong-type",
        "listy",
        """
        class Plugin(Base):
            kind = "NAME"

            def composed_variance(self, horizon):
                return [0.1] * np.size(horizon)
        """,
    ),
    "wrong-shape": interface(
        "composim-wrong-shape",
        "flat",
        """
        class Plugin(Base):
            kind = "NAME"

            def composed_variance(self, horizon):
                return np.full(2, 0.1)
        """,
    ),
    "negative-variance": interface(
        "composim-negative",
        "dip",
        """
        class Plugin(Base):
            kind = "NAME"

            def composed_variance(self, horizon):
                v = super().composed_variance(horizon)
                return np.where(late(horizon), -v, v)
        """,
    ),
    "negative-variance-compiled": interface(
        "composim-negative-compiled",
        "dipc",
        """
        class Plugin(Base):
            kind = "NAME"
            compiles = True

            def composed_variance(self, horizon):
                v = super().composed_variance(horizon)
                return np.where(late(horizon), -v, v)
        """,
    ),
    "nan-risk": interface(
        "composim-nan-risk",
        "nanrisk",
        """
        class Law(GaussianPrediction):
            def __init__(self, mean, variance, horizon):
                super().__init__(mean, variance)
                object.__setattr__(self, "horizon", np.asarray(horizon, dtype=float))

            def probability_within(self, radius):
                q = super().probability_within(radius)
                return np.where(np.broadcast_to(late(self.horizon), np.shape(q)), np.nan, q)


        class Plugin(Base):
            kind = "NAME"

            def predict(self, p_hat, v_hat, horizon, motion=None):
                h = np.asarray(horizon, dtype=float)
                return Law(p_hat + h * v_hat, self.composed_variance(h), h)
        """,
    ),
}
# Faults that show only at a step of a trial (the registry's check passes them).
AT_A_STEP = ("negative-variance", "negative-variance-compiled", "nan-risk")
# What each case's line says of the fault, beside the plug-in's name and package.
REASONS = {
    "import-error": ("ImportError", "lidar_magic"),
    "duplicate": ("also declared by package 'composim-twin-b'",),
    "abstract": ("does not implement assumed_covariance",),
    "wrong-type": ("composed_variance", "list"),
    "wrong-shape": ("composed_variance", "shape (2,)"),
    "negative-variance": ("at step", "variance -"),
    "negative-variance-compiled": ("at step", "variance -"),
    "nan-risk": ("at step", "risk nan"),
    "planner-nan-risk": ("at step", "nan"),
    "planner-raises": ("at step", "AttributeError"),
}
BUILTIN_NAME = interface("composim-shadow", "oracle", VALID)  # a built-in's name

PLANNER_HEADER = """\
from dataclasses import dataclass

import numpy as np

from planners.base import Planner, ScenePlan
"""
PLANNER_CASES: dict[str, Fake] = {
    "planner-nan-risk": Fake(
        "composim-nan-planner",
        {"composim.planners": {"nanplan": "composim_nan_planner:Plugin"}},
        PLANNER_HEADER
        + textwrap.dedent(
            """
            @dataclass(frozen=True)
            class Plugin(Planner):
                kind = "nanplan"

                def plan(self, robot, forecasts):
                    plans = [f.at(self.time_to(f, robot.u, self.speed)) for f in forecasts]
                    committed = np.logical_and.reduce([f.committed for f in forecasts])
                    risk = np.full(robot.u.shape, np.nan)
                    return ScenePlan(tuple(plans), risk, committed, committed)
            """
        ),
    ),
    "planner-raises": Fake(
        "composim-raising-planner",
        {"composim.planners": {"raiser": "composim_raising_planner:Plugin"}},
        PLANNER_HEADER
        + textwrap.dedent(
            """
            @dataclass(frozen=True)
            class Plugin(Planner):
                kind = "raiser"

                def plan(self, robot, forecasts):
                    return forecasts[0].no_such_attribute
            """
        ),
    ),
}


def write(root: Path, fake: Fake) -> None:
    """Write `fake` (and its `extra` distributions) into `root`."""
    info = root / f"{fake.module_name}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {fake.package}\nVersion: 0.1\n")
    lines = []
    for group, points in fake.entry_points.items():
        lines += [f"[{group}]", *(f"{k} = {v}" for k, v in points.items()), ""]
    (info / "entry_points.txt").write_text("\n".join(lines))
    if fake.module:
        (root / f"{fake.module_name}.py").write_text(fake.module)
    for other in fake.extra:
        write(root, other)


def composim(*args: str, path: Path | None, cwd: Path) -> subprocess.CompletedProcess:
    """`python -m sim.cli ARGS` of this environment with `path` on PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if path is not None:
        env["PYTHONPATH"] = str(path)
    return subprocess.run(
        [sys.executable, "-m", "sim.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


def assert_one_error_line(result: subprocess.CompletedProcess, *names: str) -> str:
    """Exit 2 and exactly one stderr line `composim: error: ...` holding every name."""
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 2, f"exit {result.returncode}; stderr:\n{result.stderr}"
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("composim: error:"), lines[0]
    for name in names:
        assert name in lines[0], f"'{name}' not in: {lines[0]}"
    return lines[0]


@pytest.fixture(scope="module")
def builtin_rows(tmp_path_factory) -> list[dict]:
    """The built-in run's rows without any plug-in."""
    cwd = tmp_path_factory.mktemp("plain")
    result = composim(*BUILTIN_RUN, "--format", "json", path=None, cwd=cwd)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)["rows"]


def plugin_dir(tmp_path: Path, fake: Fake) -> Path:
    root = tmp_path / "plugins"
    root.mkdir()
    write(root, fake)
    return root


def assert_builtins_unharmed(root: Path, cwd: Path, builtin_rows: list[dict]) -> None:
    result = composim(*BUILTIN_RUN, "--format", "json", path=root, cwd=cwd)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["rows"] == builtin_rows


@pytest.mark.parametrize("case", list(CASES))
def test_broken_interface_is_refused_in_one_line(case, tmp_path):
    fake = CASES[case]
    root = plugin_dir(tmp_path, fake)
    name = next(iter(fake.entry_points["composim.interfaces"]))
    result = composim("closedloop", "--interface", name, "--trials", "200", path=root, cwd=tmp_path)
    assert_one_error_line(result, name, fake.package, *REASONS[case])


@pytest.mark.parametrize("case", AT_A_STEP)
def test_fault_at_a_step_is_refused_on_a_scene(case, tmp_path):
    fake = CASES[case]
    root = plugin_dir(tmp_path, fake)
    name = next(iter(fake.entry_points["composim.interfaces"]))
    result = composim(
        "closedloop", "--scene", "two-lanes", "--interface", name, "--trials", "200",
        path=root, cwd=tmp_path,
    )  # fmt: skip
    assert_one_error_line(result, name, fake.package, *REASONS[case])


@pytest.mark.parametrize("case", [*CASES, "builtin-name", *PLANNER_CASES])
def test_builtins_still_work_beside_a_broken_plugin(case, tmp_path, builtin_rows):
    fake = {**CASES, **PLANNER_CASES, "builtin-name": BUILTIN_NAME}[case]
    assert_builtins_unharmed(plugin_dir(tmp_path, fake), tmp_path, builtin_rows)


def test_builtin_name_is_set_aside_and_the_builtin_kept(tmp_path, builtin_rows):
    root = plugin_dir(tmp_path, BUILTIN_NAME)
    assert_builtins_unharmed(root, tmp_path, builtin_rows)
    result = composim("plugins", path=root, cwd=tmp_path)
    line = assert_one_error_line(result, "oracle", BUILTIN_NAME.package)
    assert "built-in" in line


@pytest.mark.parametrize("case", [c for c in CASES if c not in AT_A_STEP])
def test_plugins_command_names_the_broken_package(case, tmp_path):
    fake = CASES[case]
    result = composim("plugins", path=plugin_dir(tmp_path, fake), cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    assert fake.package in result.stderr
    assert all(reason in result.stderr for reason in REASONS[case]), result.stderr
    assert all(line.startswith("composim: error:") for line in result.stderr.splitlines())


@pytest.mark.parametrize("case", list(PLANNER_CASES))
def test_broken_planner_is_refused_in_one_line(case, tmp_path):
    fake = PLANNER_CASES[case]
    root = plugin_dir(tmp_path, fake)
    name = next(iter(fake.entry_points["composim.planners"]))
    result = composim(
        "closedloop", "--scene", "two-lanes", "--planner", name, "--interface", "oracle",
        "--rho", "0", "--trials", "200", path=root, cwd=tmp_path,
    )  # fmt: skip
    assert_one_error_line(result, name, fake.package, *REASONS[case])


def test_sweep_of_builtins_works_beside_a_broken_interface(tmp_path):
    """A sweep that names only built-ins runs beside a broken interface plug-in (the word
    `all` is refused only where it is used)."""
    root = plugin_dir(tmp_path, CASES["import-error"])
    sweep = tmp_path / "builtins.toml"
    sweep.write_text(
        'experiment = "closedloop"\n[params]\ntrials = 100\nrho = 0.0\n'
        '[grid]\ninterface = ["independence", "oracle"]\n'
    )
    out = tmp_path / "out"
    result = composim("sweep", str(sweep), "--out", str(out), path=root, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
