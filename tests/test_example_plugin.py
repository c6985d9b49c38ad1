"""The example plug-in (examples/plugin/), installed into a venv of its own, end to end.

A temporary venv sees the project's .venv through a `.pth` file and gets the example
installed from a copy (no network, no build isolation); composim then runs in subprocesses
of that venv: the plug-in's sweep file on every executor, its scene under both engines,
its names in the help and in `composim plugins`, and its interface in a closed-form
open-loop check. The plain .venv, without the plug-in, refuses its interface's name.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path
from statistics import NormalDist

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "plugin"
PACKAGE = "composim-example-plugin"
INTERFACE, PLANNER, SCENE = "inflated", "margin", "busy-crossing"
INFLATION = 1.2  # the example's variance factor
TIMEOUT_S = 300  # [s] longest a subprocess may run
SIGMA_P, SIGMA_V, HORIZON = 0.30, 0.20, 3.0  # openloop's defaults [m, m/s, s]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["COLUMNS"] = "1000"  # help text on one line per option: names are not wrapped
    return env


def run(python: Path | str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """`python -m sim.cli ARGS` in `cwd`, its output captured, within TIMEOUT_S."""
    return subprocess.run(
        [str(python), "-m", "sim.cli", *args],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


def ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, f"exit {result.returncode}; stderr:\n{result.stderr}"
    return result


def rows(result: subprocess.CompletedProcess) -> list[dict]:
    return json.loads(ok(result).stdout)["rows"]


@pytest.fixture(scope="module")
def python(tmp_path_factory) -> Path:
    """The python of a venv that sees .venv's packages and has the example installed."""
    root = tmp_path_factory.mktemp("plugin")
    venv = root / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120
    )
    python = venv / "bin" / "python"
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.strip()
    main = sysconfig.get_paths()["purelib"]  # .venv's: composim (editable), pip, setuptools
    Path(purelib, "composim-main.pth").write_text(f"import site; site.addsitedir({main!r})\n")
    # Built from a copy: setuptools builds in the source tree (build/, *.egg-info).
    source = root / "source"
    shutil.copytree(
        EXAMPLE, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__")
    )
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--no-index", str(source)],
        cwd=root, env=_env(), capture_output=True, text=True, timeout=TIMEOUT_S,
    )  # fmt: skip
    assert install.returncode == 0, install.stdout + install.stderr
    return python


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("runs")


def sweep(python: Path, work: Path, executor: str, *extra: str) -> list[dict]:
    out = work / f"sweep-{executor}"
    args = ["--executor", executor, *extra, "--out", str(out), "--no-trials", "--format", "json"]
    return rows(run(python, "sweep", str(EXAMPLE / "sweep.toml"), *args, cwd=work))


@pytest.fixture(scope="module")
def serial_rows(python, work) -> list[dict]:
    return sweep(python, work, "serial")


def test_sweep_runs_the_plugin_parts(serial_rows):
    assert {r["interface"] for r in serial_rows} == {"independence", INTERFACE, "oracle"}
    assert len(serial_rows) == 9
    text = json.dumps(serial_rows)
    assert SCENE in text and PLANNER in text


def test_sweep_processes_gives_the_serial_rows(python, work, serial_rows):
    assert sweep(python, work, "processes", "--workers", "2") == serial_rows


@pytest.mark.dask
def test_sweep_dask_gives_the_serial_rows(python, work, serial_rows):
    assert sweep(python, work, "dask", "--workers", "2") == serial_rows


def test_engines_agree_on_the_plugin_scene(python, work):
    def closedloop(engine: str) -> list[dict]:
        args = f"--scene {SCENE} --planner {PLANNER} --interface independence,{INTERFACE}"
        args += f" --rho 0.9 --trials 50 --engine {engine} --format json"
        return rows(run(python, "closedloop", *args.split(), cwd=work))

    batch = closedloop("batch")
    assert [r["interface"] for r in batch] == ["independence", INTERFACE]
    assert closedloop("pymunk") == batch


def test_help_names_the_plugin_parts(python, work):
    top = ok(run(python, "--help", cwd=work)).stdout
    assert "plugins" in top
    text = ok(run(python, "closedloop", "--help", cwd=work)).stdout
    for name in (INTERFACE, PLANNER, SCENE):
        assert name in text, f"'{name}' is not in closedloop --help:\n{text}"


def test_plugins_lists_the_parts_and_their_package(python, work):
    report = json.loads(ok(run(python, "plugins", "--format", "json", cwd=work)).stdout)
    assert report["broken"] == []
    found = {(p["group"], p["name"]): p for p in report["plugins"]}
    for group, name in [
        ("composim.interfaces", INTERFACE),
        ("composim.planners", PLANNER),
        ("composim.scenes", SCENE),
    ]:
        assert found[(group, name)]["package"] == PACKAGE
    table = ok(run(python, "plugins", cwd=work)).stdout
    assert PACKAGE in table and INTERFACE in table


def test_interface_all_includes_the_plugin(python, work):
    args = "--interface all --rho 0 --samples 2000 --format json"
    found = rows(run(python, "openloop", *args.split(), cwd=work))
    assert INTERFACE in [r["interface"] for r in found]


def _true_variance(rho: float) -> float:
    return SIGMA_P**2 + HORIZON**2 * SIGMA_V**2 + 2 * HORIZON * rho * SIGMA_P * SIGMA_V


def test_plugin_interface_ranks_by_its_variance(python, work):
    """Inflated's variance is 1.2 x independence's, its analytic coverage is the closed
    form C(c) = 2 Phi(z_c s_I / s_true) - 1 (SPEC section 2), and at each rho the four
    interfaces rank by coverage as they rank by variance."""
    names = ("independence", INTERFACE, "oracle", "robust")
    args = f"--interface {','.join(names)} --rho=-0.9,-0.3,0.3,0.9 --samples 20000"
    found = rows(run(python, "openloop", *args.split(), "--format", "json", cwd=work))
    phi = NormalDist()
    for rho in (-0.9, -0.3, 0.3, 0.9):
        at = {r["interface"]: r for r in found if r["rho"] == rho}
        assert set(at) == set(names)
        inflated, independence = at[INTERFACE], at["independence"]
        assert inflated["variance"] == pytest.approx(
            INFLATION * independence["variance"], rel=1e-12
        )
        s_true = math.sqrt(_true_variance(rho))
        for level, coverage in inflated["analytic_coverage"].items():
            z = phi.inv_cdf((1 + float(level)) / 2)
            closed = 2 * phi.cdf(z * math.sqrt(inflated["variance"]) / s_true) - 1
            assert coverage == pytest.approx(closed, rel=1e-9, abs=1e-12), (rho, level)
        by_variance = sorted(names, key=lambda n: at[n]["variance"])
        for level in inflated["analytic_coverage"]:
            analytic = [at[n]["analytic_coverage"][level] for n in by_variance]
            sampled = [at[n]["coverage"][level] for n in by_variance]
            assert analytic == sorted(analytic), (rho, level, by_variance, analytic)
            assert sampled == sorted(sampled), (rho, level, by_variance, sampled)


def test_without_the_plugin_its_interface_is_refused(tmp_path):
    try:
        importlib.metadata.distribution(PACKAGE)
    except importlib.metadata.PackageNotFoundError:
        pass
    else:
        pytest.skip(f"{PACKAGE} is installed in this environment")
    result = run(sys.executable, "closedloop", "--interface", INTERFACE, "--trials", "200",
                 cwd=tmp_path)  # fmt: skip
    assert result.returncode == 2, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("composim: error:"), result.stderr
    assert INTERFACE in lines[0]
