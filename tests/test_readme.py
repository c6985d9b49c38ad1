"""The README's commands: each runs as shown, in under a minute, or the README says how long.

The "Using it" block is run as a newcomer would, top to bottom in a fresh directory (every
file a command reads exists or is written by a command above it). A sweep shown anywhere
whose size would take more than a minute must have its duration stated beside its name.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.engines import DEFAULT_CHUNK_TRIALS
from sim.parallel.sweepfile import load_sweep
from sim.parallel.tasks import plan_tasks

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
MINUTE_S = 60.0  # [s] the longest a shown command may take without saying so
# Closed-loop trial-conditions a minute holds in one process here (~80,000/s, with margin).
TRIALS_PER_MINUTE = 3_000_000


def section(title: str) -> str:
    start = README.index(f"## {title}\n")
    end = README.find("\n## ", start + 1)
    return README[start : end if end >= 0 else None]


def commands(text: str) -> list[list[str]]:
    """The composim command lines of the sh blocks of `text`, comments dropped."""
    found = []
    for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            words = shlex.split(line, comments=True)
            if words and words[0].endswith("bin/composim"):
                found.append(words[1:])
    return found


def test_every_sweep_the_readme_shows_is_quick_or_its_duration_is_stated():
    shown = {words[1] for words in commands(README) if words[0] == "sweep"}
    assert shown, "the README shows no sweep"
    for name in sorted(shown):
        sweep = load_sweep(ROOT / name)
        tasks = plan_tasks(sweep, DEFAULT_CHUNK_TRIALS)
        work = sum(t.trials for t in tasks) if sweep.experiment == "closedloop" else len(tasks)
        if work <= TRIALS_PER_MINUTE:
            continue
        stated = re.search(re.escape(f"`{name}`") + r"[^.]*?\b\d[\d.]* (core-)?hours?\b", README)
        assert stated, f"{name}: {work:,} trial-conditions and no duration stated beside it"
        for way in ("--executor processes", "--executor dask"):
            assert way in README


def test_using_it_runs_as_shown_each_command_under_a_minute(tmp_path):
    """Each command of "Using it", in order, in a fresh directory holding the repository's
    runs/ files; `paper` is left to the tests of the reproduction (its time is stated)."""
    shutil.copytree(ROOT / "runs", tmp_path / "runs", ignore=shutil.ignore_patterns("*-sweep"))
    shown = commands(section("Using it"))
    assert [w[0] for w in shown].count("audit") >= 2
    for words in shown:
        if words[0] == "paper":
            assert re.search(r"`paper` \d+ s", README)
            continue
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-m", "sim.cli", *words],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=MINUTE_S * 3,  # a loaded test machine; the bound is checked below
            env=_env(),
        )
        seconds = time.perf_counter() - t0
        assert proc.returncode == 0, (words, proc.stderr)
        assert seconds < MINUTE_S, (words, seconds)


def _env() -> dict:
    import os

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return env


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
