"""A paper run's results files against the pinned reference: byte-identical, within the
cross-machine tolerance, or which numbers differ.

composim makes two promises about a paper run (README, "The reproduction"):

- On one machine with the locked environment, the results files are byte-identical run
  after run: the reference was written by such a run.
- On any machine, every number is within `RELATIVE_TOLERANCE` of the reference, and every
  integer (counts of collisions, stop steps, trials) and every text is exact. What moves
  between machines is the summation order of OpenBLAS, whose kernel depends on the CPU.

The reference is the results files themselves, kept readable in the repository under
`runs/reference/<protocol>/`. The comparison walks results.json as a tree and each CSV
cell by cell, so that a difference is named by its place (`extensions.dependence[12].ece`,
`table1.csv:5:coverage_0.95`).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

REFERENCE_DIR = Path(__file__).resolve().parents[2] / "runs" / "reference"
# The files a paper run's numbers live in (the rest of a run directory is rendered from them).
RESULTS_FILES = (
    "results.json",
    "table1.csv",
    "sensitivity.csv",
    "calibration.csv",
    "extensions/budget_guarantee.csv",
    "extensions/comparisons.csv",
    "extensions/coverage_map.csv",
    "extensions/dependence.csv",
    "extensions/temporal.csv",
)
# The largest relative difference measured between the OpenBLAS kernels that run on one
# x86-64 CPU (Prescott, Nehalem, Sandybridge, Haswell) is 1.9e-9 (an ECE of the dependence
# study, full run); NumPy's SIMD dispatch and numba's target CPU move nothing. The
# tolerance is some 50 times that: far above the last bits a summation order moves, far
# below any number's Monte Carlo error (1e-3 relative and more) and below one sample of a
# coverage or rate (1 / 300,000 = 3e-6), so that a count that flips is caught.
RELATIVE_TOLERANCE = 1e-7
# Two floats this close are within tolerance whatever their ratio (a sum that is 0 on one
# machine may be 1e-17 on another); the difference is still reported, as relative 0.
ABSOLUTE_TOLERANCE = 1e-12


@dataclass(frozen=True)
class Difference:
    """One number (or text) of a run that is not the reference's."""

    place: str  # results.json path or CSV file:line:column
    run: object
    reference: object
    relative: float  # |run - reference| / max(|run|, |reference|); inf for a mismatch

    @property
    def within_tolerance(self) -> bool:
        return self.relative <= RELATIVE_TOLERANCE

    def describe(self) -> str:
        return f"{self.place}: run {self.run!r}, reference {self.reference!r}" + (
            f" (relative difference {self.relative:.2g})" if math.isfinite(self.relative) else ""
        )


ENVIRONMENT = "environment.json"  # the reference run's manifest environment, beside its files


@dataclass(frozen=True)
class Comparison:
    """The outcome of comparing a run's results files with the reference's."""

    reference: Path
    identical: bool  # every file byte for byte
    numbers: int  # numbers compared
    differences: tuple[Difference, ...]  # every place whose value is not the reference's
    environment: dict | None = None  # the run's (its manifest's), if recorded
    reference_environment: dict | None = None

    @property
    def same_environment(self) -> bool:
        """Whether the run's environment is the reference's (then the bytes must agree):
        the Python, the packages, NumPy's SIMD features and every BLAS kernel."""
        ours, theirs = self.environment, self.reference_environment
        return ours is not None and theirs is not None and _computing(ours) == _computing(theirs)

    @property
    def beyond_tolerance(self) -> tuple[Difference, ...]:
        return tuple(d for d in self.differences if not d.within_tolerance)

    @property
    def largest(self) -> Difference | None:
        return max(self.differences, key=lambda d: d.relative, default=None)

    @property
    def holds(self) -> bool:
        """Whether the cross-machine promise holds (the byte promise implies it)."""
        return not self.beyond_tolerance

    @property
    def ok(self) -> bool:
        """Whether the promise that applies holds: byte-identical in the reference's own
        environment, within tolerance in any other."""
        return self.identical or (self.holds and not self.same_environment)

    def summary(self) -> list[str]:
        """The checker's report: one line when the promise holds, else one per number."""
        where = _shown(self.reference)
        if self.identical:
            return [f"byte-identical to the reference {where} ({len(RESULTS_FILES)} files)"]
        largest = self.largest
        if self.holds and largest is None:  # equal values written otherwise (not composim's)
            return [f"equal in value to the reference {where}, not byte for byte"]
        if self.holds:
            line = (
                f"within tolerance of the reference {where}: {len(self.differences)} of "
                f"{self.numbers} numbers differ, largest relative difference "
                f"{largest.relative:.2g} at {largest.place} (tolerance {RELATIVE_TOLERANCE:g})"
            )
            if self.same_environment:
                return [
                    line + "; but not byte-identical in the reference's own environment, "
                    "where it must be: a change moved these numbers"
                ]
            return [line + self._why()]
        beyond = self.beyond_tolerance
        return [
            f"beyond tolerance of the reference {where}: {len(beyond)} of {self.numbers} "
            f"numbers (tolerance {RELATIVE_TOLERANCE:g} relative, integers and text exact)",
            *(f"  {d.describe()}" for d in beyond),
        ]

    def _why(self) -> str:
        """What differs between the two environments, as a clause ("" if unknown)."""
        ours, theirs = self.environment, self.reference_environment
        if ours is None or theirs is None:
            return ""
        ours, theirs = _computing(ours), _computing(theirs)
        changed = []
        for key, label in (("python", "Python"), ("libc", "libc")):
            if ours[key] != theirs[key]:
                changed.append(f"{label} {theirs[key]} -> {ours[key]}")
        packages_ours, packages_theirs = ours["packages"] or {}, theirs["packages"] or {}
        for name in sorted(set(packages_ours) | set(packages_theirs)):
            a, b = packages_theirs.get(name), packages_ours.get(name)
            if a != b:
                changed.append(f"{name} {a} -> {b}")
        for key, label in (("numpy_simd_found", "NumPy SIMD"), ("blas", "BLAS")):
            if ours[key] != theirs[key]:
                changed.append(f"{label} {_listed(theirs[key])} -> {_listed(ours[key])}")
        return "; environment: " + ", ".join(changed) if changed else "; same environment"


def reference_for(protocol: str) -> Path:
    """The pinned reference of a protocol ("paper" or "quick")."""
    return REFERENCE_DIR / ("quick" if protocol == "quick" else "paper")


def compare_run(run_dir: Path, reference: Path | None = None) -> Comparison:
    """Compare a paper run directory's results files with the reference.

    Args:
        run_dir: A paper run directory (`composim paper --out`).
        reference: The reference directory; by default the pinned one of the run's protocol
            (quick or full, read from its results.json).

    Raises:
        FileNotFoundError: A results file is missing from the run or the reference.
        ValueError: A results file is not valid JSON or CSV.
    """
    run_dir = Path(run_dir)
    if reference is None:
        protocol = _load_json("results.json", (run_dir / "results.json").read_bytes())
        if not isinstance(protocol, dict):
            raise ValueError("results.json: not a results document (not a JSON object)")
        reference = reference_for(protocol.get("protocol", "paper"))
    reference = Path(reference)
    identical, numbers, differences = True, 0, []
    for name in RESULTS_FILES:
        ours, theirs = (run_dir / name).read_bytes(), (reference / name).read_bytes()
        if ours == theirs:
            numbers += _count(name, theirs)
            continue
        identical = False
        count, found = _compare_file(name, ours, theirs)
        numbers += count
        differences += found
    return Comparison(
        reference,
        identical,
        numbers,
        tuple(differences),
        environment=_manifest_environment(run_dir / "manifest.json"),
        reference_environment=_environment_file(reference / ENVIRONMENT),
    )


def relative_difference(a: float, b: float) -> float:
    """|a - b| relative to the larger magnitude; 0 when the two are within the absolute
    floor of each other."""
    if a == b or (math.isnan(a) and math.isnan(b)):
        return 0.0
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.inf
    gap = abs(a - b)
    if gap <= ABSOLUTE_TOLERANCE:
        return 0.0
    return gap / max(abs(a), abs(b))


def _compare_file(name: str, ours: bytes, theirs: bytes) -> tuple[int, list[Difference]]:
    if name.endswith(".json"):
        pairs = _json_pairs(_load_json(name, ours), _load_json(name, theirs), "")
    else:
        pairs = _csv_pairs(name, _load_csv(name, ours), _load_csv(name, theirs))
    count, found = 0, []
    for place, a, b in pairs:
        count += _is_number(b)
        difference = _difference(place, a, b)
        if difference is not None:
            found.append(difference)
    return count, found


def _count(name: str, data: bytes) -> int:
    """The numbers of a file (for the report of an identical file)."""
    if name.endswith(".json"):
        doc = _load_json(name, data)
        pairs = _json_pairs(doc, doc, "")
    else:
        rows = _load_csv(name, data)
        pairs = _csv_pairs(name, rows, rows)
    return sum(_is_number(b) for _, _, b in pairs)


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _difference(place: str, a, b) -> Difference | None:
    """The difference of one value pair; None when they are equal (floats: any amount
    within the absolute floor is equal)."""
    if isinstance(a, float) and isinstance(b, float):
        if a == b or (math.isnan(a) and math.isnan(b)):
            return None
        return Difference(place, a, b, relative_difference(a, b))  # 0 within the floor
    if type(a) is type(b) and a == b:
        return None
    return Difference(place, a, b, math.inf)  # integers, text, null and shapes: exact


def _load_json(name: str, data: bytes):
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:  # also an integer of 4,300+ digits
        raise ValueError(f"{name}: not a results document ({exc})") from None
    except RecursionError:
        raise ValueError(f"{name}: not a results document (nested too deeply)") from None


def _json_pairs(a, b, place: str) -> Iterator[tuple[str, object, object]]:
    """Every leaf of two JSON trees, paired by place; a shape mismatch is one leaf."""
    if isinstance(a, dict) and isinstance(b, dict):
        if list(a) != list(b):  # other keys, or the same in another order: named, then the
            yield (place or "(top)") + " keys", list(a), list(b)  # shared ones compared
        for key in b:
            if key in a:
                yield from _json_pairs(a[key], b[key], f"{place}.{key}" if place else key)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            yield f"{place} length", len(a), len(b)
            return
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            yield from _json_pairs(x, y, f"{place}[{i}]")
    else:
        yield place, a, b


def _load_csv(name: str, data: bytes) -> list[list[str]]:
    try:
        return list(csv.reader(io.StringIO(data.decode("utf-8"))))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{name}: not a results CSV ({exc})") from None


def _csv_pairs(name: str, a: list[list[str]], b: list[list[str]]):
    """Every cell of two CSV files, paired by line and column; a cell of several
    space-separated values (an interval) gives one pair per value."""
    if not b or (a[:1] != b[:1]):
        yield f"{name} header", a[:1], b[:1]
        return
    header = b[0]
    if len(a) != len(b):
        yield f"{name} lines", len(a), len(b)
        return
    for line, (ra, rb) in enumerate(zip(a[1:], b[1:], strict=True), start=2):
        if not len(ra) == len(rb) == len(header):
            yield f"{name}:{line} cells", len(ra), len(rb)
            continue
        for column, x, y in zip(header, ra, rb, strict=True):
            xs, ys = x.split(" "), y.split(" ")
            if len(xs) != len(ys):
                yield f"{name}:{line}:{column}", x, y
                continue
            for k, (u, v) in enumerate(zip(xs, ys, strict=True)):
                suffix = f"[{k}]" if len(ys) > 1 else ""
                yield f"{name}:{line}:{column}{suffix}", _cell(u), _cell(v)


def _cell(text: str):
    """A CSV cell as JSON would hold it: an int, a float, or the text."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _manifest_environment(path: Path) -> dict | None:
    try:
        environment = json.loads(path.read_text(encoding="utf-8")).get("environment")
    except (OSError, ValueError, AttributeError):
        return None
    return environment if isinstance(environment, dict) else None


def _environment_file(path: Path) -> dict | None:
    try:
        environment = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return environment if isinstance(environment, dict) else None


def _computing(environment: dict) -> dict:
    """What of an environment moves numbers: the BLAS kernels without thread counts."""
    blas = environment.get("blas") or []
    return {
        "python": environment.get("python"),
        "libc": environment.get("libc"),
        "packages": environment.get("packages"),
        "numpy_simd_found": environment.get("numpy_simd_found"),
        "blas": sorted(
            f"{b.get('library')} {b.get('version')} {b.get('architecture')}"
            for b in blas
            if isinstance(b, dict)
        ),
    }


def _listed(values) -> str:
    return ", ".join(map(str, values or ())) or "none"


def _shown(path: Path) -> str:
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def write_reference(run_dir: Path, reference: Path) -> None:
    """Make `run_dir`'s results files the reference (a change that moves numbers says so
    in its commit): copies them, and its manifest's environment as environment.json."""
    import shutil

    run_dir, reference = Path(run_dir), Path(reference)
    environment = _manifest_environment(run_dir / "manifest.json")
    if environment is None:
        raise ValueError(f"{run_dir}: no environment in its manifest.json")
    for name in RESULTS_FILES:
        (reference / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_dir / name, reference / name)
    text = json.dumps(environment, indent=2) + "\n"
    (reference / ENVIRONMENT).write_text(text, encoding="utf-8")
