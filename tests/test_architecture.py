"""The layout of the code: each role imports only the roles below it, and nothing cycles.

Every import statement of the four packages is read with `ast` (including imports inside
functions), so these hold for all the code, not only for what a test run happens to load.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("estimators", "planners", "sim", "viz")

# Roles from the bottom up: a module may import its own role and the roles below it.
# sim's own top-level modules (errors, options) sit below every sim role; the command
# line sits on top of everything, viz included (SPEC section 1).
LAYERS = (
    ("estimators",),
    ("planners",),
    ("sim",),
    ("sim.stats", "sim.io"),
    ("sim.model",),
    ("sim.engines",),
    ("sim.experiments",),
    ("sim.report", "sim.audit"),
    ("sim.parallel",),
    ("viz",),
    ("sim.cli", "sim.api"),  # the front ends: the command line and the public API
)


def _modules() -> dict[str, Path]:
    mods = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


MODULES = _modules()


def _imported(module: str, path: Path) -> set[str]:
    """Every name the module imports (absolute), resolved to a module of ours or left as is."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return names


def _owner(name: str) -> str | None:
    """The module of ours that `name` (a module or a name inside one) belongs to."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


GRAPH = {m: {o for n in _imported(m, p) if (o := _owner(n)) and o != m} for m, p in MODULES.items()}


def _role(module: str) -> tuple[int, str]:
    """(layer, role) of a module: the longest role prefix that names it."""
    best = None
    for rank, roles in enumerate(LAYERS):
        for role in roles:
            if (module == role or module.startswith(role + ".")) and (
                best is None or len(role) > len(best[1])
            ):
                best = (rank, role)
    assert best is not None, module
    return best


def test_no_import_cycles():
    """No module reaches itself through imports (cycles of any length)."""
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH[m]):
            # importing a module loads its packages first: an edge to an ancestor package is
            # not a cycle of the code (the package's own imports are followed from it)
            if m.startswith(d + "."):
                continue
            if state.get(d) == 1:
                cycles.append(" -> ".join([*stack[stack.index(d) :], d]))
            elif d not in state:
                visit(d, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m, [])
    assert not cycles, cycles


@pytest.mark.parametrize("module", sorted(MODULES))
def test_roles_import_only_downwards(module):
    """A module imports its own role and the roles below it (LAYERS), never above."""
    rank, role = _role(module)
    upward = []
    for d in GRAPH[module]:
        if d.startswith(module + "."):
            continue  # a package's own submodules
        d_rank, d_role = _role(d)
        if d_role != role and d_rank >= rank:
            upward.append(d)
    assert not upward, f"{module} ({role}) imports {sorted(upward)}"


def test_only_viz_draws_and_only_the_cli_imports_viz():
    """rerun and matplotlib are imported in viz only; of sim, only sim.cli imports viz."""
    for module, path in MODULES.items():
        names = _imported(module, path)
        draws = {n for n in names if n.split(".")[0] in ("rerun", "matplotlib")}
        if not module.startswith("viz"):
            assert not draws, f"{module} imports {sorted(draws)}"
        uses_viz = any(n == "viz" or n.startswith("viz.") for n in names)
        if module.startswith(("sim", "estimators", "planners")):
            front_end = module.startswith(("sim.cli", "sim.api"))
            assert not uses_viz or front_end, f"{module} imports viz"
