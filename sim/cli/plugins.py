"""`composim plugins`: the installed plug-ins, the package each comes from, and the broken ones."""

from __future__ import annotations

import sys

from sim.errors import UsageError, shown

FORMATS = ("table", "json")


def registries() -> list:
    """Every registry that plug-ins join, in the order they are listed."""
    from estimators.interfaces import INTERFACES
    from planners.base import PLANNERS
    from sim.model.scenefile import PIPELINE_SCENES, SCENES

    return [INTERFACES, PLANNERS, SCENES, PIPELINE_SCENES]


def plugin_rows() -> tuple[list[dict], list]:
    """(a row per plug-in part: group, name, package, version, object; the problems)."""
    rows, problems = [], []
    for registry in registries():
        for name in registry:
            origin = registry.origin(name)
            if origin.builtin:
                continue
            rows.append(
                {
                    "group": registry.group,
                    "name": name,
                    "package": origin.package,
                    "version": origin.version,
                    "object": origin.target,
                }
            )
        problems.extend(registry.problems())
    return rows, problems


def cmd_plugins(args) -> int:
    """The plug-ins as a table or JSON on stdout; each broken one as one line on stderr and
    exit status 2 (the others, and every built-in, stay usable)."""
    if args.format not in FORMATS:
        raise UsageError(f"--format: '{args.format}' is not one of {', '.join(FORMATS)}")
    rows, problems = plugin_rows()
    groups = ", ".join(r.group for r in registries())
    if args.format == "json":
        from sim.io.formats import to_json

        broken = [
            {"group": p.group, "name": p.name, "package": p.origin.package,
             "version": p.origin.version, "object": p.origin.target, "problem": p.reason}
            for p in problems
        ]  # fmt: skip
        sys.stdout.write(to_json({"groups": groups.split(", "), "plugins": rows, "broken": broken}))
    elif rows:
        from sim.io.formats import to_table

        columns = [(k, lambda r, k=k: shown(r[k])) for k in ("group", "name", "package", "version")]
        columns.append(("object", lambda r: shown(r["object"])))
        sys.stdout.write(to_table(rows, columns))
    elif not problems:
        print(f"no plug-ins installed (entry point groups: {groups})")
    for problem in problems:
        print(f"composim: error: {shown(problem.line())}", file=sys.stderr)
    return 2 if problems else 0
