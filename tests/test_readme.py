"""The README's commands: each runs as written, in the order written, in under a minute,
or the README says how long.

Every line of every sh block of the README is run, top to bottom, as written (by bash, in
one fresh directory, as a newcomer would after `make paper`), or it is skipped by one of the
rules of `SKIPS`, each with its reason: a line that no rule names is run, so a new command
that fails fails here. A sweep shown anywhere whose size would take more than a minute must
have its duration stated beside its name.
"""

from __future__ import annotations

import functools
import itertools
import os
import re
import resource
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from sim.engines import DEFAULT_CHUNK_TRIALS
from sim.parallel.sweepfile import load_sweep
from sim.parallel.tasks import plan_tasks

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
MAKEFILE = (ROOT / "Makefile").read_text(encoding="utf-8")
MINUTE_S = 60.0  # [s] the longest a shown command may take without saying so
# Closed-loop trial-conditions a minute holds in one process here (~80,000/s, with margin).
TRIALS_PER_MINUTE = 3_000_000
FENCE = re.compile(r"^```(\S*)\n(.*?)^```", flags=re.S | re.M)
TRIPWIRE = "ran-a-viewer"  # written in the clone by its stand-in viewer, if it is run


def section(title: str) -> str:
    start = README.index(f"## {title}\n")
    end = README.find("\n## ", start + 1)
    return README[start : end if end >= 0 else None]


def sh_lines(text: str) -> list[str]:
    """The command lines of the sh blocks of `text`, in order and as written (with their
    comments; continued lines joined), blank and comment-only lines dropped."""
    found = []
    for language, block in FENCE.findall(text):
        if language != "sh":
            continue
        for line in block.replace("\\\n", " ").splitlines():
            if shlex.split(line, comments=True):
                found.append(line)
    return found


def commands(text: str) -> list[list[str]]:
    """The composim command lines of the sh blocks of `text`, comments dropped."""
    found = []
    for line in sh_lines(text):
        words = shlex.split(line, comments=True)
        if words[0].endswith("bin/composim"):
            found.append(words[1:])
    return found


def _yours() -> set[str]:
    """The files the README names as standing for the reader's own."""
    names = set()
    for clause in re.findall(r"\(([^()]*) stand for yours\)", README):
        names.update(re.findall(r"`([^`]+)`", clause))
    return names


@functools.cache
def _sweep_work(name: str) -> int:
    """A sweep file's work: closed-loop trial-conditions, or tasks for the other experiments."""
    sweep = load_sweep(ROOT / name)
    tasks = plan_tasks(sweep, DEFAULT_CHUNK_TRIALS)
    return sum(t.trials for t in tasks) if sweep.experiment == "closedloop" else len(tasks)


def _duration_stated(name: str) -> bool:
    return bool(re.search(re.escape(f"`{name}`") + r"[^.]*?\b\d[\d.]* (core-)?hours?\b", README))


def _is_long_sweep_of_stated_duration(words: list[str]) -> bool:
    if words[1:2] != ["sweep"]:
        return False
    name = next(w for w in words[2:] if not w.startswith("-"))
    return _sweep_work(name) > TRIALS_PER_MINUTE and _duration_stated(name)


EXAMPLE_PLUGIN = "examples/plugin"  # the example plug-in, and the names of its parts
EXAMPLE_PARTS = {"inflated", "margin", "busy-crossing"}


def _needs_the_example_plugin(word: str) -> bool:
    return EXAMPLE_PLUGIN in word or bool(EXAMPLE_PARTS & set(word.split(",")))


# Lines of the README that are not run, each rule with its reason; the first that matches
# a line's words (the program first) decides. Anything else is run.
SKIPS: list[tuple[str, Callable[[list[str]], bool]]] = [
    ("runs the test suite, this test among them", lambda w: w[:2] == ["make", "test"]),
    (
        "installs or needs the example plug-in (tests/test_example_plugin.py runs these "
        "in a venv of its own)",
        lambda w: any(_needs_the_example_plugin(x) for x in w),
    ),
    (
        "opens the Rerun viewer, a GUI",
        lambda w: Path(w[0]).name == "rerun" or "--view" in w,
    ),
    (
        "needs a Dask scheduler of the reader's own (tcp://HOST)",
        lambda w: any(x.startswith("tcp://HOST") for x in w),
    ),
    (
        "a sweep of hours (its duration is stated beside it)",
        _is_long_sweep_of_stated_duration,
    ),
    ("reads the reader's own files", lambda w: bool(_yours() & set(w))),
]


def skip_reason(line: str) -> str | None:
    words = shlex.split(line, comments=True)
    return next((why for why, rule in SKIPS if rule(words)), None)


def _make_paper_stand_in() -> str:
    """`make paper`, quick: the Makefile's own `paper` command with `--quick` (a tenth of
    the work), so that `runs/paper/` is a paper run directory written by composim."""
    recipe = re.search(r"^paper:.*\n\t(.*)$", MAKEFILE, flags=re.M)
    assert recipe, "the Makefile has no paper target"
    words = recipe.group(1).split()
    assert words[:2] == ["$(BIN)/composim", "paper"], words
    assert words[words.index("--out") + 1] == "runs/paper", words
    return shlex.join([".venv/bin/composim", *words[1:], "--quick", "--quiet"])


def _fresh_clone(tmp_path: Path) -> Path:
    """A directory holding what a clone holds for the README's commands: the repository's
    runs/ files and a `.venv/bin` whose composim runs this checkout, whose python is this
    interpreter, and whose viewer (rerun, composim's --view) only leaves a mark that it ran."""
    here = tmp_path / "clone"

    def runs_written_here(folder: str, names: list[str]) -> list[str]:
        """Run directories composim wrote in this checkout (`make paper`'s, sweeps'...)."""
        return [n for n in names if (Path(folder) / n / "manifest.json").is_file()]

    shutil.copytree(ROOT / "runs", here / "runs", ignore=runs_written_here)
    shutil.copytree(ROOT / EXAMPLE_PLUGIN, here / EXAMPLE_PLUGIN, ignore=runs_written_here)
    bin_ = here / ".venv" / "bin"
    bin_.mkdir(parents=True)
    scripts = {
        "composim": (
            f'case " $* " in *" --view "*) echo "composim $*" >> {TRIPWIRE}; exit 1;; esac\n'
            f'exec {shlex.quote(sys.executable)} -m sim.cli "$@"'
        ),
        "python": f'exec {shlex.quote(sys.executable)} "$@"',
        "rerun": f'echo "$@" >> {TRIPWIRE}; exit 1',
    }
    for name, body in scripts.items():
        (bin_ / name).write_text(f"#!/bin/sh\n{body}\n", encoding="utf-8")
        (bin_ / name).chmod(0o755)
    return here


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


def _cpu_of_children() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _run(line: str, cwd: Path) -> tuple[subprocess.CompletedProcess, float, float]:
    """Run one line as written, by bash, in `cwd`: its process, its wall-clock seconds and
    the CPU seconds of its processes."""
    t0, cpu0 = time.perf_counter(), _cpu_of_children()
    proc = subprocess.run(
        ["bash", "-c", line],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=MINUTE_S * 3,  # a loaded test machine; the bound is checked by the caller
        env=_env(),
    )
    return proc, time.perf_counter() - t0, _cpu_of_children() - cpu0


def _files_read(words: list[str]) -> list[str]:
    """The files a skipped command names to read: its path-like words that are not an
    output, a redirection target, an address or the reader's own."""
    outputs = {"--out", "--rrd", "--example", ">", ">>"}
    return [
        w
        for before, w in itertools.pairwise(words)
        if not w.startswith("-")
        and before not in outputs
        and w not in (">", ">>")
        and "://" not in w
        and w not in _yours()
        and ("/" in w or Path(w).suffix in {".toml", ".rrd", ".csv", ".parquet"})
    ]


def test_every_code_block_with_commands_is_an_sh_block():
    """A command shown in a block of another kind would be missed by the tests below."""
    for language, block in FENCE.findall(README):
        if language == "sh":
            continue
        for line in block.splitlines():
            assert not re.match(r"\s*(\.venv/bin/|composim |make |\$ )", line), (language, line)


def test_the_skip_rules_name_what_they_should():
    """Each rule skips what it says and nothing else: "Using it" is run whole, the viewer's
    lines and the hour-long, remote and reader's-own lines are skipped, each by its rule."""
    lines = sh_lines(README)
    assert lines[0].split()[:2] == ["make", "paper"], "the README starts with `make paper`"
    assert all(skip_reason(line) is None for line in sh_lines(section("Using it")))
    assert {"log.csv", "log.parquet"} <= _yours()
    skipped = {line: skip_reason(line) for line in lines if skip_reason(line)}
    for line, why in skipped.items():
        words = shlex.split(line, comments=True)
        assert (
            words[:2] == ["make", "test"]
            or Path(words[0]).name == "rerun"
            or "--view" in words
            or "runs/large.toml" in words
            or _yours() & set(words)
            or any(_needs_the_example_plugin(w) for w in words)
        ), (line, why)
    assert set(skipped.values()) == {why for why, _ in SKIPS}, "a rule that skips nothing"
    assert any(Path(shlex.split(line)[0]).name == "rerun" for line in skipped)
    assert sum("runs/large.toml" in line for line in skipped) >= 4
    run = [line for line in lines if line not in skipped]
    assert len(run) >= 12, run


def test_the_viewer_would_be_noticed_if_it_were_run(tmp_path):
    """The stand-in clone's viewer (`.venv/bin/rerun`, `composim ... --view`) leaves a mark
    and fails, so the run below would notice one of the viewer's lines being run."""
    here = _fresh_clone(tmp_path)
    viewer = [line for line in sh_lines(section("Viewing recordings")) if skip_reason(line)]
    assert len(viewer) == 2, viewer
    for line in viewer:
        proc, _, _ = _run(line, here)
        assert proc.returncode != 0, line
    assert len((here / TRIPWIRE).read_text().splitlines()) == 2


def assert_under_a_minute(line: str, seconds: float, cpu: float) -> None:
    """A shown command takes under a minute: its wall-clock time, or, while the machine is
    oversubscribed by other work (load average above its cores), the CPU time of its
    processes (which bounds an idle machine's wall-clock time for work that computes)."""
    load = os.getloadavg()[0]
    busy = load > (os.cpu_count() or 1)
    assert seconds < MINUTE_S or (busy and cpu < MINUTE_S), (
        line,
        f"{seconds:.1f} s, {cpu:.1f} CPU-s, load average {load:.1f}",
    )


def test_every_command_runs_as_written_in_order_each_under_a_minute(tmp_path):
    """Every README command not skipped by a rule, in the order written, in one fresh
    directory that first holds what `make paper` leaves (its quick stand-in)."""
    here = _fresh_clone(tmp_path)
    ran, skipped = [], []
    for line in sh_lines(README):
        words = shlex.split(line, comments=True)
        if words[:2] == ["make", "paper"]:
            proc, _, _ = _run(_make_paper_stand_in(), here)
            assert proc.returncode == 0, (line, proc.stderr)
            assert (here / "runs/paper/manifest.json").is_file()
            continue
        why = skip_reason(line)
        if why:
            for name in _files_read(words):
                assert (here / name).exists(), (line, why, f"{name} does not exist")
            skipped.append((line, why))
            continue
        proc, seconds, cpu = _run(line, here)
        print(f"{seconds:6.1f} s {cpu:6.1f} CPU-s  {line}")  # shown by pytest -s or on failure
        assert proc.returncode == 0, (line, proc.stdout[-2000:], proc.stderr[-2000:])
        assert_under_a_minute(line, seconds, cpu)
        ran.append(words)
    assert not (here / TRIPWIRE).exists(), (here / TRIPWIRE).read_text()
    assert any(line.startswith(".venv/bin/rerun ") for line, _ in skipped)
    assert [w[1] for w in ran if w[0].endswith("composim")].count("check") == 1
    assert skipped


def test_every_sweep_the_readme_shows_is_quick_or_its_duration_is_stated():
    shown = {words[1] for words in commands(README) if words[0] == "sweep"}
    assert shown, "the README shows no sweep"
    # the example plug-in's sweep loads only where the plug-in is installed: its size and
    # time are tests/test_example_plugin.py's
    for name in sorted(n for n in shown if not n.startswith(EXAMPLE_PLUGIN)):
        work = _sweep_work(name)
        if work <= TRIALS_PER_MINUTE:
            continue
        assert _duration_stated(name), (
            f"{name}: {work:,} trial-conditions and no duration stated beside it"
        )
        for way in ("--executor processes", "--executor dask"):
            assert way in README


@pytest.mark.parametrize(
    "title", ["Using it", "Sweeps", "Auditing your own modules' residual logs"]
)
def test_files_the_readme_reads_exist_or_are_yours(title):
    """A file a shown command reads exists in the repository, is written by a command shown
    before it, or is named as the reader's own."""
    written: set[str] = set()
    for words in commands(section(title)):
        if words[0] == "audit" and "--example" in words:
            written.add(words[words.index("--example") + 1])
            continue
        if words[0] in ("audit", "sweep"):
            name = words[1]
            yours = f"`{name}`" in section(title) and "stand for yours" in section(title)
            assert (ROOT / name).exists() or name in written or yours, name
