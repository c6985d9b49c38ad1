"""The plug-in registry: built-ins first, plug-ins through entry points, problems set aside."""

from __future__ import annotations

import numpy as np
import pytest

import estimators.registry as registry_module
from estimators.interfaces import INTERFACES, Independence, check_interface_class
from estimators.registry import BUILTIN, PluginError, Registry


class FakeDist:
    def __init__(self, name: str, version: str = "1.0") -> None:
        self.name, self.version, self.metadata = name, version, {"Name": name}


class FakeEntryPoint:
    """What `importlib.metadata` gives: a name, a value, its distribution, `load()`."""

    def __init__(self, name, obj, package="pkg", group="composim.test") -> None:
        self.name, self.group, self.value = name, group, f"{package.replace('-', '_')}:obj"
        self.dist, self._obj = FakeDist(package), obj

    def load(self):
        if isinstance(self._obj, BaseException):
            raise self._obj
        return self._obj


def registry_with(monkeypatch, entry_points, accept=lambda name, obj: obj) -> Registry:
    monkeypatch.setattr(registry_module, "installed_entry_points", lambda group: entry_points)
    r = Registry("composim.test", "part", accept)
    r.register("builtin", "B")
    return r


def test_plugins_join_after_the_builtins_with_their_origin(monkeypatch):
    r = registry_with(monkeypatch, [FakeEntryPoint("extra", "E", "their-pkg")])
    assert list(r) == ["builtin", "extra"]
    assert r["extra"] == "E" and r.is_plugin("extra") and not r.is_plugin("builtin")
    assert r.origin("extra").package == "their-pkg" and r.origin("builtin").package == BUILTIN
    assert r.problems() == ()


@pytest.mark.parametrize(
    "entry_points, name, reason",
    [
        ([FakeEntryPoint("broken", ImportError("no module named x"))], "broken", "ImportError"),
        ([FakeEntryPoint("builtin", "X")], "builtin", "taken by a built-in"),
        ([FakeEntryPoint("Bad:Name", "X")], "Bad:Name", "lower-case"),
        (
            [FakeEntryPoint("twice", "X", "pkg-a"), FakeEntryPoint("twice", "Y", "pkg-b")],
            "twice",
            "also declared by package 'pkg-b'",
        ),
    ],
)
def test_a_plugin_that_cannot_be_used_is_set_aside_in_one_line(
    monkeypatch, entry_points, name, reason
):
    r = registry_with(monkeypatch, entry_points)
    assert r["builtin"] == "B"  # never hidden
    [problem] = r.problems()
    line = problem.line()
    assert reason in line and "\n" not in line and "package 'pkg" in line
    if name != "builtin":
        assert name not in r
        with pytest.raises(PluginError, match=reason):
            r[name]


def test_the_check_of_a_registry_sets_a_wrong_part_aside(monkeypatch):
    def accept(name, obj):
        if not isinstance(obj, str):
            raise TypeError(f"{obj!r} is not a string")
        return obj

    r = registry_with(monkeypatch, [FakeEntryPoint("number", 3)], accept)
    assert "TypeError: 3 is not a string" in r.problems()[0].line()


def test_entry_points_are_read_once_on_first_lookup(monkeypatch):
    calls = []

    def entry_points(group):
        calls.append(group)
        return []

    monkeypatch.setattr(registry_module, "installed_entry_points", entry_points)
    r = Registry("composim.test", "part", lambda n, o: o)
    r.register("a", 1)
    assert calls == []  # registering reads nothing
    assert list(r) == ["a"] and "a" in r and r["a"] == 1 and len(r) == 1
    assert calls == ["composim.test"]


class Inflated(Independence):
    kind = "inflated-test"

    def composed_variance(self, horizon):
        return 1.2 * super().composed_variance(horizon)


class Abstract(Independence):
    kind = "abstract-test"
    composed_variance = None


class WrongShape(Independence):
    kind = "wrong-shape"

    def composed_variance(self, horizon):
        return [1.0]


class Negative(Independence):
    kind = "negative"

    def composed_variance(self, horizon):
        return np.full(np.shape(horizon), -1.0)


@pytest.mark.parametrize(
    "cls, name, message",
    [
        (Inflated, "inflated-test", None),
        (Inflated, "other", "kind is 'inflated-test', not its name 'other'"),
        (int, "int", "not a subclass"),
        (WrongShape, "wrong-shape", "composed_variance of 3 horizons gave list"),
        (Negative, "negative", "variance -1 at horizon 0 s"),
    ],
)
def test_an_interface_plugin_is_tried_before_it_is_registered(cls, name, message):
    if message is None:
        check_interface_class(name, cls)
        return
    with pytest.raises((TypeError, ValueError), match=message):
        check_interface_class(name, cls)


def test_every_builtin_interface_passes_the_plugin_check():
    for name, cls in INTERFACES.items():
        check_interface_class(name, cls)


def test_a_plugin_that_raises_systemexit_on_import_is_set_aside(monkeypatch):
    r = registry_with(
        monkeypatch, [FakeEntryPoint("exits", SystemExit(3)), FakeEntryPoint("fine", "F")]
    )
    assert r["builtin"] == "B" and r["fine"] == "F"  # the others still load
    assert "SystemExit: 3" in r.problems()[0].line()


def test_a_name_another_namespace_holds_is_set_aside(monkeypatch):
    monkeypatch.setattr(
        registry_module, "installed_entry_points", lambda group: [FakeEntryPoint("x", "X")]
    )
    r = Registry("composim.test", "part", lambda n, o: o, taken=lambda n: "a built-in other")
    assert "x" not in r and "taken by a built-in other" in r.problems()[0].line()


def test_threads_wait_for_the_plugins_being_loaded(monkeypatch):
    """A second thread's lookup while a plug-in imports (Dask runs tasks in threads) waits
    for it, instead of finding the registry half loaded."""
    import threading
    import time

    started = threading.Event()

    class Slow(FakeEntryPoint):
        def load(self):
            started.set()
            time.sleep(0.3)
            return "S"

    r = registry_with(monkeypatch, [Slow("slow", None)])
    seen = {}
    first = threading.Thread(target=lambda: seen.setdefault("first", r["slow"]))
    first.start()
    started.wait(5)
    seen["second"] = r.get("slow")
    first.join()
    assert seen == {"first": "S", "second": "S"}


def test_guard_names_the_part_and_where(monkeypatch):
    r = registry_with(monkeypatch, [FakeEntryPoint("extra", type("E", (), {"kind": "extra"}))])
    cls = r["extra"]
    message = r"^part 'extra' \(plugin pkg 1.0\) at step 4: ZeroDivisionError: division"
    with pytest.raises(PluginError, match=message), r.guard(cls, "at step 4"):
        raise ZeroDivisionError("division by zero")
    with pytest.raises(KeyboardInterrupt), r.guard(cls, "at step 4"):
        raise KeyboardInterrupt
    own = r.register("own", type("Own", (), {"kind": "own"}))
    notebook = type("Notebook", (own,), {})  # a subclass under the same kind
    assert r.is_foreign(cls) and not r.is_foreign(own) and r.is_foreign(notebook)


def test_a_plugin_scene_path_must_be_absolute(tmp_path):
    from sim.model.scenefile import BUILTIN_SCENES_DIR, _plugin_scene

    accept = _plugin_scene(pipelines=False)
    with pytest.raises(ValueError, match="relative path"):
        accept("mine", "runs/scenes/two-lanes.toml")
    assert accept("mine", BUILTIN_SCENES_DIR / "two-lanes.toml").is_absolute()
    with pytest.raises(ValueError, match=r"declare it in composim\.pipelines"):
        accept("mine", BUILTIN_SCENES_DIR.parent / "pipelines" / "kalman-crossing.toml")
