"""Registries of named parts (interfaces, planners, scenes): composim's own and plug-ins.

A registry maps the names the command line accepts to the parts behind them. composim's
own parts register on import, through `Registry.register`; any installed package adds parts
of its own by declaring entry points in the registry's group (``composim.interfaces``,
``composim.planners``, ``composim.scenes``, ``composim.pipelines``), and the registry loads
them through the same `register` the first time anything looks up a name that is not a
built-in's (or lists the names), in whichever process looks: the command line, a worker
process, a Dask worker. Nothing is read before that, and the installed packages' entry
points are read once per process for every group.

A plug-in that cannot be used (its import raises, its object is not the kind of part the
registry holds or fails the registry's check, its name is a built-in's or another
package's) is set aside as a `Problem`: one line naming its package. It never hides a
built-in and never raises until its own name is asked for (`PluginError`).

This module sits below every role, so each role's registry is one of these.
"""

from __future__ import annotations

import functools
import inspect
import re
import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

BUILTIN = "composim"  # the package of the built-in parts
NAME = re.compile(r"[a-z0-9][a-z0-9_.-]{0,63}")  # a plug-in's name (lower case, no ':' or ',')
REASON_CHARS = 240  # a reason longer than this is cut: a message is one line


class PluginError(ValueError):
    """A plug-in that cannot be used was asked for; the message is one line naming it."""


@dataclass(frozen=True)
class Origin:
    """Where a part comes from.

    Attributes:
        package: The distribution that provides it ("composim" for a built-in).
        version: That distribution's version.
        target: The object, as ``module:qualified.name`` (the entry point's value).
    """

    package: str
    version: str
    target: str

    @property
    def builtin(self) -> bool:
        return self.package == BUILTIN


@dataclass(frozen=True)
class Problem:
    """A plug-in that was set aside, and why (one line)."""

    group: str
    name: str
    origin: Origin
    reason: str

    def line(self) -> str:
        o = self.origin
        return (
            f"plugin '{self.name}' of {self.group} from package '{o.package}' "
            f"{o.version} ({o.target}): {self.reason}"
        )


def one_line(error: BaseException) -> str:
    """An exception as one short line: its type and the first line of its message."""
    text = str(error).strip().splitlines()
    message = f"{type(error).__name__}: {text[0]}" if text else type(error).__name__
    if len(message) > REASON_CHARS:
        message = message[: REASON_CHARS - 1] + "…"
    return message


_ENTRY_POINTS: Any = None
_ENTRY_POINTS_LOCK = threading.Lock()


def installed_entry_points(group: str) -> list:
    """The installed packages' entry points of `group` (read once per process, every
    group at once; sorted by name, then package)."""
    global _ENTRY_POINTS
    with _ENTRY_POINTS_LOCK:
        if _ENTRY_POINTS is None:
            from importlib.metadata import entry_points

            _ENTRY_POINTS = entry_points()
    found = list(_ENTRY_POINTS.select(group=group))
    return sorted(found, key=lambda ep: (ep.name, _package(ep)[0]))


def _package(ep) -> tuple[str, str]:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "unknown", "?"
    name = dist.metadata["Name"] or dist.name or "unknown"
    return str(name), str(dist.version)


class Registry(Mapping):
    """Named parts of one kind: the built-ins, then the plug-ins of an entry point group.

    Args:
        group: The entry point group whose plug-ins join this registry.
        what: What a part is, for messages ("interface").
        accept: Called with (name, object) of each plug-in; returns the part to register
            (the object itself, or one made from it) or raises with the reason.
        taken: What else holds a name in the same namespace (another registry's
            built-in, say), or None: a plug-in of that name is set aside.
    """

    def __init__(
        self,
        group: str,
        what: str,
        accept: Callable[[str, Any], Any],
        taken: Callable[[str], str | None] = lambda name: None,
    ) -> None:
        self.group, self.what, self._accept, self._taken = group, what, accept, taken
        self._parts: dict[str, Any] = {}
        self._origins: dict[str, Origin] = {}
        self._problems: dict[str, Problem] = {}
        self._loaded = self._loading = False
        self._lock = threading.RLock()

    def register(self, name: str, part: Any, origin: Origin | None = None) -> Any:
        """Add `part` under `name` (a built-in unless `origin` says otherwise).

        Raises:
            ValueError: the name is taken by another part.
        """
        with self._lock:
            held = self._parts.get(name)
            if held is not None and held is not part:
                raise ValueError(f"{self.what} '{name}' is registered twice")
            self._parts[name] = part
            self._origins[name] = origin  # None: a built-in (its origin made when asked)
        return part

    def _load(self) -> None:
        if self._loaded:
            return
        with self._lock:  # another thread waits here until the plug-ins are loaded
            if self._loaded or self._loading:  # loading: a plug-in's own import looks up
                return
            self._loading = True
            try:
                by_name: dict[str, list] = {}
                for ep in installed_entry_points(self.group):
                    by_name.setdefault(ep.name, []).append(ep)
                for name, eps in by_name.items():
                    self._load_one(name, eps)
            finally:
                self._loaded, self._loading = True, False

    def _load_one(self, name: str, eps: list) -> None:
        origin = Origin(*_package(eps[0]), eps[0].value)
        if len(eps) > 1:
            others = ", ".join(f"'{_package(ep)[0]}'" for ep in eps[1:])
            self._set_aside(name, origin, f"the name is also declared by package {others}")
            return
        if name in self._parts:
            held = self._origins[name]
            whose = "a built-in" if held is None else f"package '{held.package}'"
            self._set_aside(name, origin, f"the name is taken by {whose} {self.what}")
            return
        taken = self._taken(name)
        if taken:
            self._set_aside(name, origin, f"the name is taken by {taken}")
            return
        if not NAME.fullmatch(name):
            reason = "a name is lower-case letters, digits, '.', '_' and '-' (64 at most)"
            self._set_aside(name, origin, reason)
            return
        try:
            part = self._accept(name, eps[0].load())
        except KeyboardInterrupt:
            raise
        except BaseException as error:  # a plug-in's fault, even SystemExit: set it aside
            self._set_aside(name, origin, one_line(error))
            return
        self._parts[name] = part
        self._origins[name] = origin

    def _set_aside(self, name: str, origin: Origin, reason: str) -> None:
        key = name if name not in self._problems else f"{name} ({origin.package})"
        self._problems[key] = Problem(self.group, name, origin, reason)

    def __getitem__(self, name: str) -> Any:
        if self._origins.get(name, False) is None:  # a built-in: no plug-in can take it
            return self._parts[name]
        self._load()
        try:
            return self._parts[name]
        except KeyError:
            problem = self._problems.get(name)
            if problem is not None and name not in self._parts:
                raise PluginError(problem.line()) from None
            raise

    def __contains__(self, name: object) -> bool:
        if self._origins.get(name, False) is None:  # a built-in's name
            return True
        self._load()
        return name in self._parts

    def __iter__(self) -> Iterator[str]:
        self._load()
        return iter(list(self._parts))

    def __len__(self) -> int:
        self._load()
        return len(self._parts)

    def origin(self, name: str) -> Origin:
        """Where the part `name` comes from."""
        self._load()
        origin = self._origins[name]
        return Origin(BUILTIN, _version(), _target(self._parts[name])) if origin is None else origin

    def is_plugin(self, name: str) -> bool:
        """Whether `name` is a plug-in's part (not one of composim's own)."""
        return not self.origin(name).builtin

    def is_foreign(self, cls: type) -> bool:
        """Whether a part of class `cls` is not one of composim's own: a plug-in's, or a
        class that is not the one registered under its `kind` (a subclass made in a
        notebook). The engines check a foreign part's values at every step."""
        kind = getattr(cls, "kind", None)
        if kind not in self or self._parts[kind] is not cls:
            return True
        return self._origins[kind] is not None

    def label_of(self, cls: type) -> str:
        """How messages name a part of class `cls`: ``interface 'name'``, with its package
        when it is a plug-in's (`plugin_label`)."""
        kind = getattr(cls, "kind", "?")
        return self.plugin_label(kind) if kind in self else f"{self.what} '{kind}'"

    @contextmanager
    def guard(self, cls: type, where: str):
        """Turn whatever a foreign part's code raises inside (its own exception, even
        SystemExit, or a `PluginError` of a bad value) into one `PluginError` line naming
        the part, its package and `where` ("at step 3")."""
        try:
            yield
        except (KeyboardInterrupt, MemoryError):  # the user's and the machine's, not its
            raise
        except BaseException as exc:
            reason = str(exc) if isinstance(exc, PluginError) else one_line(exc)
            raise PluginError(f"{self.label_of(cls)} {where}: {reason}") from None

    def problems(self) -> tuple[Problem, ...]:
        """The plug-ins set aside, by name."""
        self._load()
        return tuple(self._problems[k] for k in sorted(self._problems))

    def plugin_label(self, name: str) -> str:
        """``kind 'name'`` for a built-in, with ``(plugin PACKAGE VERSION)`` for a plug-in:
        how messages name the part."""
        o = self.origin(name)
        where = "" if o.builtin else f" (plugin {o.package} {o.version})"
        return f"{self.what} '{name}'{where}"


def check_part_class(name: str, cls: Any, base: type) -> None:
    """A plug-in's class: a subclass of `base` that implements every abstract method and
    whose `kind` is its entry point's name.

    Raises:
        TypeError or ValueError: the first of these that fails, in one line.
    """
    where = f"{base.__module__}.{base.__qualname__}"
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise TypeError(f"{cls!r} is not a subclass of {where}")
    if inspect.isabstract(cls):
        missing = ", ".join(sorted(cls.__abstractmethods__))
        raise TypeError(f"{cls.__qualname__} does not implement {missing}")
    kind = getattr(cls, "kind", None)
    if kind != name:
        raise ValueError(f"{cls.__qualname__}.kind is {kind!r}, not its name '{name}'")


def _target(part: Any) -> str:
    module = getattr(part, "__module__", None)
    qualname = getattr(part, "__qualname__", None)
    if module and qualname:
        return f"{module}:{qualname}"
    return repr(part)


@functools.cache
def _version() -> str:
    try:
        from importlib.metadata import version

        return version(BUILTIN)
    except Exception:  # composim run from a checkout that is not installed
        return "?"
