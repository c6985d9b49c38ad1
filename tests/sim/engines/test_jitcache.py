"""A numba cache that cannot be read is rebuilt (or bypassed) with one line, never a traceback.

Each test compiles small functions of a module written to its own temporary directory, so
their cache (in that directory's `__pycache__/`) is the test's own and compiles in a fraction
of a second; `composim closedloop` on a corrupted cache of the kernel itself is checked in
`test_compiled.py`.
"""

from __future__ import annotations

import importlib.util
import os
import pickle
import re

import numba
import numba.core.caching
import pytest

from sim.engines import jitcache

SOURCE = """
def twice(x):
    return 2.0 * x


def twice_more(x):
    return 4.0 * x
"""
SIGNATURE = "float64(float64)"
REBUILT = r"composim: the compiled engine's cache in .+ was unreadable \(\w+\); rebuilt it"


@pytest.fixture
def module(tmp_path, monkeypatch):
    """A fresh module of two small functions, its numba cache in its own `__pycache__/`."""
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")  # not $NUMBA_CACHE_DIR: in-tree
    monkeypatch.setattr(jitcache, "_said", False)
    path = tmp_path / "tiny.py"
    path.write_text(SOURCE)
    spec = importlib.util.spec_from_file_location(f"tiny_{abs(hash(tmp_path))}", path)
    tiny = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tiny)
    return tiny


def compiled(function):
    return jitcache.compile_cached(function, SIGNATURE, nogil=True)


def loaded_from_cache(dispatcher) -> bool:
    return sum(dispatcher.stats.cache_hits.values()) == 1


def own_files(dispatcher) -> dict[str, str]:
    """{'nbi': path, 'nbc': path} of the function's cache."""
    files = jitcache.cache_files(dispatcher)
    return {name.rpartition(".")[2]: name for name in files}


def lines(capsys) -> list[str]:
    captured = capsys.readouterr()
    assert captured.out == ""
    return captured.err.splitlines()


def test_a_good_cache_is_written_then_loaded_silently(module, capsys):
    first = compiled(module.twice)
    assert first(1.5) == 3.0 and not loaded_from_cache(first)
    assert sorted(own_files(first)) == ["nbc", "nbi"]
    second = compiled(module.twice)
    assert second(1.5) == 3.0 and loaded_from_cache(second)
    assert lines(capsys) == []
    with pytest.raises(TypeError):  # as njit(signature): no other signature compiles
        second("1.5")


def _junk(data: bytes) -> bytes:
    return b"\x80\x05junk that no pickle reads" * 8


def _truncated(data: bytes) -> bytes:
    return data[: len(data) // 2]


def _empty(data: bytes) -> bytes:
    return b""


def _flipped_pickle_opcode(data: bytes) -> bytes:
    return b"\xff" + data[1:]


CORRUPTIONS = {
    "junk": _junk,
    "truncated": _truncated,
    "empty": _empty,
    "bad opcode": _flipped_pickle_opcode,
}


@pytest.mark.parametrize("kind", ["nbi", "nbc"])
@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
def test_an_unreadable_file_is_rebuilt_with_one_line(module, capsys, kind, corruption):
    files = own_files(compiled(module.twice))
    with open(files[kind], "rb") as f:
        data = f.read()
    with open(files[kind], "wb") as f:
        f.write(CORRUPTIONS[corruption](data))
    capsys.readouterr()
    repaired = compiled(module.twice)
    assert repaired(1.5) == 3.0 and not loaded_from_cache(repaired)
    (line,) = lines(capsys)
    assert re.fullmatch(REBUILT, line), line
    again = compiled(module.twice)  # the rebuilt cache is written and good
    assert again(1.5) == 3.0 and loaded_from_cache(again)
    assert lines(capsys) == []


def test_a_cache_of_another_numba_version_or_source_is_recompiled_silently(module, capsys):
    """numba's own checks: the index holds its numba version and a hash of the source."""
    files = own_files(compiled(module.twice))
    with open(files["nbi"], "wb") as f:
        pickle.dump("0.1.0", f, protocol=-1)
        f.write(b"what an older numba wrote")
    first = compiled(module.twice)
    assert first(1.5) == 3.0 and not loaded_from_cache(first)
    with open(module.__file__, "a") as f:  # numba's stamp: a hash of the source file
        f.write("# edited\n")
    second = compiled(module.twice)
    assert second(1.5) == 3.0 and not loaded_from_cache(second)
    assert loaded_from_cache(compiled(module.twice))
    assert lines(capsys) == []


def test_only_the_functions_own_files_are_removed(module, capsys):
    mine = own_files(compiled(module.twice))
    theirs = own_files(compiled(module.twice_more))
    directory = os.path.dirname(mine["nbi"])
    strangers = {
        os.path.join(directory, name): f"junk of {name}".encode()
        for name in (
            "notes.txt",
            os.path.basename(mine["nbi"]) + ".tmp.0123456789abcdef",
            os.path.basename(mine["nbi"]).replace("twice", "twice_again"),
            os.path.basename(mine["nbc"]).replace(".1.nbc", ".x.nbc"),
        )
    }
    strangers[theirs["nbi"]] = b"junk in the other function's index"
    for path, data in strangers.items():
        with open(path, "wb") as f:
            f.write(data)
    with open(mine["nbi"], "wb") as f:
        f.write(b"junk")
    assert compiled(module.twice)(1.5) == 3.0
    assert len(lines(capsys)) == 1
    for path, data in strangers.items():
        with open(path, "rb") as f:
            assert f.read() == data, path


def test_two_broken_caches_in_one_process_give_one_line(module, capsys):
    for function in (module.twice, module.twice_more):
        with open(own_files(compiled(function))["nbi"], "wb") as f:
            f.write(b"junk")
    assert compiled(module.twice)(1.0) == 2.0
    assert compiled(module.twice_more)(1.0) == 4.0
    assert len(lines(capsys)) == 1


def test_a_cache_that_cannot_be_removed_is_bypassed(module, capsys, monkeypatch):
    files = own_files(compiled(module.twice))
    with open(files["nbi"], "wb") as f:
        f.write(b"junk")

    def refuse(path):
        raise PermissionError(13, "Permission denied", path)

    monkeypatch.setattr(jitcache.os, "remove", refuse)
    bypassed = compiled(module.twice)
    assert bypassed(1.5) == 3.0
    (line,) = lines(capsys)
    assert line.endswith("could not be replaced; compiled without it")
    with open(files["nbi"], "rb") as f:
        assert f.read() == b"junk"  # left as it was


def test_a_cache_that_cannot_be_written_compiles_in_memory_silently(module, capsys, monkeypatch):
    def refuse(self, path):
        raise PermissionError(13, "Permission denied", path)

    monkeypatch.setattr(numba.core.caching.IndexDataCacheFile, "_open_for_write", refuse)
    function = compiled(module.twice)
    assert function(1.5) == 3.0 and not loaded_from_cache(function)
    assert not jitcache.cache_files(function)
    assert lines(capsys) == []


def test_no_cache_directory_compiles_in_memory_silently(module, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(numba.core.caching.CacheImpl, "_locator_classes", [])
    assert compiled(module.twice)(1.5) == 3.0
    assert not list(tmp_path.rglob("*.nb[ic]"))
    assert lines(capsys) == []


def test_an_error_that_is_not_the_caches_is_raised(module, capsys):
    """A function that does not compile raises numba's error, and nothing is said about
    the cache."""
    with pytest.raises(numba.core.errors.TypingError):
        jitcache.compile_cached(module.twice, "float64(unicode_type)")
    assert lines(capsys) == []
