"""Outputs against hostile surroundings: what `--force` may delete, and paths the system
refuses.

- A replacement is all or nothing: where the system refuses to remove one file of the old
  run (an immutable file: `chattr +i` where the file system has it, else the same refusal
  simulated in-process), or an interrupt comes half-way, the old run stays whole and is
  still recognised as composim's by a later `--force`; what a killed replacement left
  aside is removed by the next one.
- `--force` deletes only what the manifest names, composim's exact temporary names
  (`.NAME.XXXXXXXX.part` of such a NAME) and a sweep's task files of its own task count;
  a `--resume` removes only its own temporary files.
- `audit --example FILE --force` replaces only the example log composim wrote, byte for
  byte; a user's log in its format stays.
- A path the system refuses (a name over 255 bytes, one whose temporary name would be, a
  loop of symbolic links, a part that is a file, a path too long) is one line naming the
  option and the reason, exit 2, before any work and with nothing written; an `--out` that
  is a link, a file or someone's directory is refused for that reason, never sent to
  `--force`.

Everything is made here, in a temporary directory; the tests run as root, where file modes
are no obstacle.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import json
import os
import stat
import subprocess
from pathlib import Path

import pytest

from sim.audit.example import example_log_text
from sim.cli import main
from sim.io.lock import LOCK
from sim.model.randomness import DEFAULT_SEED

PRECIOUS = b"precious work\n"
# sha256 of `composim audit --example` with the default seed: its bytes, and so its numbers,
# are those of every earlier version
EXAMPLE_SHA256 = "e95ad1641ed88106fc44bfef9471d5feb74c2c7dd51d3a14d8af6256ee9b273f"


def assert_one_error_line(status, err, *parts):
    assert status == 2, err
    assert err.startswith("composim: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err, err
    for part in parts:
        assert part in err, err


def snapshot(path: Path) -> dict:
    """Every entry at and below `path` as lstat sees it: kind, bytes, link target, mode."""
    path = Path(path)

    def entry(p: Path):
        st = os.lstat(p)
        if stat.S_ISLNK(st.st_mode):
            return ("link", os.readlink(p))
        if stat.S_ISREG(st.st_mode):
            return ("file", p.read_bytes(), stat.S_IMODE(st.st_mode))
        if stat.S_ISDIR(st.st_mode):
            return ("dir", stat.S_IMODE(st.st_mode))
        return (stat.S_IFMT(st.st_mode),)

    found = {".": entry(path)}
    if stat.S_ISDIR(os.lstat(path).st_mode):
        for p in path.rglob("*"):
            found[str(p.relative_to(path))] = entry(p)
    return found


def quietly(*argv) -> None:
    """Run composim here, its output kept from the next command's."""
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main([str(a) for a in argv]) == 0


def closedloop_run(d: Path, name: str = "run") -> Path:
    out = d / name
    quietly("closedloop", "--trials=20", "--rho=0", "--out", out)
    return out


SWEEP = (
    'experiment = "closedloop"\n[params]\ntrials = 40\ninterface = "oracle"\n'
    "[grid]\nrho = [0.0, 0.5]\n"
)


def sweep_run(d: Path, name: str = "sweep") -> Path:
    """A finished sweep of 6 tasks (2 points of 3 chunks), each with its record and part."""
    (d / "s.toml").write_text(SWEEP)
    out = d / name
    quietly("sweep", d / "s.toml", "--out", out, "--chunk-trials=16")
    return out


def force_sweep(cli_here, d: Path, out: Path):
    return cli_here("sweep", d / "s.toml", "--out", out, "--chunk-trials=16", "--force")


# ------------------------------------------------------- 1. a replacement is all or nothing


def _chattr(flag: str, path: Path) -> bool:
    try:
        proc = subprocess.run(["chattr", flag, str(path)], capture_output=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return False
    return proc.returncode == 0


@contextlib.contextmanager
def unremovable(path: Path, how: str, monkeypatch):
    """`path` cannot be removed, renamed or replaced while the block runs: made immutable
    (`chattr +i`), or, "simulated", the system calls refuse it as they would (EPERM)."""
    if how == "chattr":
        if not _chattr("+i", path):
            pytest.skip("chattr +i does not work here")
        try:
            yield
        finally:
            _chattr("-i", path)
        return
    st = os.lstat(path)
    key = (st.st_dev, st.st_ino)

    def is_it(name, dir_fd) -> bool:
        try:
            found = os.stat(name, dir_fd=dir_fd, follow_symlinks=False)
        except (OSError, TypeError, ValueError):
            return False
        return (found.st_dev, found.st_ino) == key

    def refuse(name):
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM), os.fsdecode(name))

    real_rename, real_replace, real_unlink = os.rename, os.replace, os.unlink

    def rename(src, dst, *, src_dir_fd=None, dst_dir_fd=None):
        if is_it(src, src_dir_fd):
            refuse(src)
        return real_rename(src, dst, src_dir_fd=src_dir_fd, dst_dir_fd=dst_dir_fd)

    def replace(src, dst, *, src_dir_fd=None, dst_dir_fd=None):
        if is_it(src, src_dir_fd) or is_it(dst, dst_dir_fd):
            refuse(dst)
        return real_replace(src, dst, src_dir_fd=src_dir_fd, dst_dir_fd=dst_dir_fd)

    def unlink(name, *, dir_fd=None):
        if is_it(name, dir_fd):
            refuse(name)
        return real_unlink(name, dir_fd=dir_fd)

    with monkeypatch.context() as m:
        m.setattr(os, "rename", rename)
        m.setattr(os, "replace", replace)
        m.setattr(os, "unlink", unlink)
        m.setattr(os, "remove", unlink)
        yield


HOW = ["chattr", "simulated"]


@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("member", ["summary.csv", "manifest.json", "config.toml"])
def test_a_force_refused_half_way_leaves_the_old_run_whole(
    member, how, tmp_path, cli_here, monkeypatch
):
    """The issue's reproduction: `chattr +i D/summary.csv`, then `--force`. One line, exit
    2, the old run byte for byte as it was, and a later --force replaces it."""
    out = closedloop_run(tmp_path)
    before = snapshot(out)
    with unremovable(out / member, how, monkeypatch):
        status, stdout, err = cli_here("closedloop", "--trials=20", "--out", out, "--force")
        assert_one_error_line(status, err, "--out", f"'{member}'", "left as it was")
        assert stdout == ""
        assert snapshot(out) == before
        again = cli_here("closedloop", "--trials=20", "--out", out, "--force")
        assert_one_error_line(again[0], again[2], f"'{member}'")  # still composim's run
        assert snapshot(out) == before
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert status == 0, err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["command"] == "calibration" and manifest["status"] == "complete"
    assert sorted(p.name for p in out.iterdir()) == sorted(["manifest.json", *manifest["files"]])


@pytest.mark.parametrize("how", HOW)
@pytest.mark.parametrize("member", ["trials/part-00004.parquet", "tasks/00001.json", "trials"])
def test_a_sweep_refused_half_way_keeps_its_folders_and_files(
    member, how, tmp_path, cli_here, monkeypatch
):
    """A file in a folder, or a folder whose files cannot leave it: all put back, folders
    included, and the run is recognised afterwards."""
    out = sweep_run(tmp_path)
    before = snapshot(out)
    if member == "trials" and how == "simulated":
        member = "trials/part-00000.parquet"  # what an immutable folder refuses first
    with unremovable(out / member, how, monkeypatch):
        status, _, err = force_sweep(cli_here, tmp_path, out)
        assert_one_error_line(status, err, "--out", "left as it was")
        assert snapshot(out) == before
    assert force_sweep(cli_here, tmp_path, out)[0] == 0


def test_an_interrupt_while_the_old_run_is_set_aside_puts_it_back(tmp_path, cli_here, monkeypatch):
    """Ctrl-C in the middle of a replacement (here: at its third file): exit 130, and the
    old run is whole again, nothing set aside left."""
    out = closedloop_run(tmp_path)
    before = snapshot(out)
    calls = {"n": 0}
    real_rename, real_unlink = os.rename, os.unlink

    def count():
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt

    def rename(src, dst, **kw):
        count()
        return real_rename(src, dst, **kw)

    def unlink(name, **kw):
        count()
        return real_unlink(name, **kw)

    with monkeypatch.context() as m:
        m.setattr(os, "rename", rename)
        m.setattr(os, "unlink", unlink)
        status, _, err = cli_here("closedloop", "--trials=20", "--out", out, "--force")
    assert status == 130, err
    assert snapshot(out) == before


def _set_aside(
    out: Path, names: list[str], *, manifest_too: bool = False, index: bool = True
) -> Path:
    """What a replacement killed half-way (SIGKILL) leaves: some files moved into a
    folder `.composim-old.XXXXXXXX`, numbered, its index written before the first move."""
    aside = out / ".composim-old.0123abcd"
    aside.mkdir()
    moved = names + (["manifest.json"] if manifest_too else [])
    if index:
        (aside / "index.json").write_text(json.dumps({str(i): n for i, n in enumerate(moved)}))
    for i, name in enumerate(moved):
        os.rename(out / name, aside / str(i))
    (out / LOCK).write_text("999999999\n")  # the killed writer's stale lock
    return aside


@pytest.mark.parametrize("manifest_too", [False, True], ids=["manifest in place", "all aside"])
def test_what_a_killed_replacement_set_aside_is_replaced(manifest_too, tmp_path, cli_here):
    out = closedloop_run(tmp_path)
    names = ["config.toml", "summary.csv", "summary.md", "trials.parquet"]
    _set_aside(out, names if manifest_too else names[:2], manifest_too=manifest_too)
    (tmp_path / "beside.txt").write_bytes(PRECIOUS)
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert status == 0, err
    manifest = json.loads((out / "manifest.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == sorted(["manifest.json", *manifest["files"]])
    assert (tmp_path / "beside.txt").read_bytes() == PRECIOUS


@pytest.mark.parametrize(
    "make",
    [
        lambda a: (a / "notes.txt").write_bytes(PRECIOUS),  # not a number
        lambda a: (a / "7").symlink_to("/etc/passwd"),  # a link
        lambda a: (a / "8").mkdir(),  # a folder
    ],
    ids=["named file", "link", "folder"],
)
def test_a_set_aside_folder_holding_anything_else_is_refused(make, tmp_path, cli_here):
    out = closedloop_run(tmp_path)
    make(_set_aside(out, ["summary.csv"]))
    before = snapshot(tmp_path)
    status, _, err = cli_here("closedloop", "--trials=20", "--out", out, "--force")
    assert_one_error_line(status, err, ".composim-old.0123abcd/")
    assert snapshot(tmp_path) == before


def _interrupt_at(monkeypatch, func: str, when, *, after: bool = False):
    """Make os.<func> raise KeyboardInterrupt at the call for which `when(args, kw)` is
    true (before the call, or `after` it returned); the other calls as they were."""
    real = getattr(os, func)
    fired = {"done": False}

    def wrapped(*args, **kw):
        hit = not fired["done"] and when(args, kw)
        if hit and not after:
            fired["done"] = True
            raise KeyboardInterrupt
        result = real(*args, **kw)
        if hit:
            fired["done"] = True
            raise KeyboardInterrupt
        return result

    monkeypatch.setattr(os, func, wrapped)
    return fired


@pytest.mark.parametrize("after", [False, True], ids=["before it", "as it returns"])
def test_an_interrupt_while_the_set_aside_run_is_deleted_finishes_the_deletion(
    after, tmp_path, cli_here, monkeypatch
):
    """Ctrl-C after the manifest's move (the commit point), as the old run set aside is
    deleted: the deletion is finished (no half-deleted old run is left), exit 130, and a
    later run writes the directory."""
    out = closedloop_run(tmp_path)
    with monkeypatch.context() as m:
        fired = _interrupt_at(
            m, "unlink", lambda a, kw: a[0] == "0" and "dir_fd" in kw, after=after
        )
        status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert fired["done"] and status == 130, err
    assert not [p for p in out.rglob("*") if p.name != LOCK], sorted(out.rglob("*"))
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert status == 0, err


def test_an_interrupt_at_the_manifests_move_puts_everything_back(tmp_path, cli_here, monkeypatch):
    """Ctrl-C as the manifest is moved (before the commit point): all put back."""
    out = closedloop_run(tmp_path)
    before = snapshot(out)
    with monkeypatch.context() as m:
        fired = _interrupt_at(m, "rename", lambda a, kw: a[0] == "manifest.json")
        status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert fired["done"] and status == 130, err
    assert snapshot(out) == before


def test_an_interrupt_as_the_set_aside_folder_is_made_leaves_nothing(
    tmp_path, cli_here, monkeypatch
):
    """Ctrl-C the moment mkdir of `.composim-old.XXXXXXXX` returns: the empty folder is
    removed again, the old run untouched."""
    out = closedloop_run(tmp_path)
    before = snapshot(out)
    with monkeypatch.context() as m:
        fired = _interrupt_at(
            m, "mkdir", lambda a, kw: str(a[0]).startswith(".composim-old."), after=True
        )
        status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert fired["done"] and status == 130, err
    assert snapshot(out) == before


def test_a_failed_put_back_names_what_is_left_and_keeps_its_index(tmp_path, cli_here, monkeypatch):
    """A refusal half-way, then putting back refused too: the line names the file left
    set aside and its number, the folder's index maps it to its name, and a later
    --force replaces what is there."""
    out = closedloop_run(tmp_path)
    summary = (out / "summary.csv").read_bytes()
    real_rename = os.rename

    def rename(src, dst, *, src_dir_fd=None, dst_dir_fd=None):
        if src == "trials.parquet":  # the move refused: put back what was moved
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM), src)
        if dst == "summary.csv":  # putting back refused
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM), dst)
        return real_rename(src, dst, src_dir_fd=src_dir_fd, dst_dir_fd=dst_dir_fd)

    with monkeypatch.context() as m:
        m.setattr(os, "rename", rename)
        status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert_one_error_line(status, err, "'trials.parquet'", "'summary.csv' as", ".composim-old.")
    (aside,) = out.glob(".composim-old.*")
    index = json.loads((aside / "index.json").read_text())
    (number,) = [n for n, rel in index.items() if rel == "summary.csv"]
    assert f"'summary.csv' as {number}" in err
    assert (aside / number).read_bytes() == summary
    assert sorted(p.name for p in aside.iterdir()) == sorted(["index.json", number])
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert status == 0, err
    assert not list(out.glob(".composim-old.*"))


@pytest.mark.parametrize(
    "spoil",
    [
        lambda a: (a / "index.json").unlink(),  # no index
        lambda a: (a / "index.json").write_text("{not json"),  # not one
        lambda a: (a / "index.json").write_text('{"0": "../../x"}'),  # not a member name
        lambda a: (a / "9").write_bytes(PRECIOUS),  # a number the index does not list
    ],
    ids=["no index", "bad index", "escaping index", "unlisted number"],
)
@pytest.mark.parametrize("manifest_too", [False, True], ids=["manifest in place", "all aside"])
def test_a_set_aside_folder_without_its_index_is_refused(spoil, manifest_too, tmp_path, cli_here):
    """Numbered files in a `.composim-old.XXXXXXXX` folder are composim's only with its
    index listing them: a directory holding nothing else is not deleted on their word."""
    out = closedloop_run(tmp_path)
    names = ["config.toml", "summary.csv", "summary.md", "trials.parquet"]
    spoil(_set_aside(out, names, manifest_too=manifest_too))
    before = snapshot(tmp_path)
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert_one_error_line(status, err, "--out", ".composim-old.0123abcd", "refusing")
    assert snapshot(tmp_path) == before


def test_a_directory_of_numbered_files_alone_is_not_composims(tmp_path, cli_here):
    """The review's case: only `.composim-old.XXXXXXXX/<digits>`, no manifest, no index."""
    out = tmp_path / "mine"
    (out / ".composim-old.0123abcd").mkdir(parents=True)
    (out / ".composim-old.0123abcd" / "0").write_bytes(PRECIOUS)
    before = snapshot(tmp_path)
    status, _, err = cli_here("calibration", "--reps=2", "--out", out, "--force")
    assert_one_error_line(status, err, ".composim-old.0123abcd", "index")
    assert snapshot(tmp_path) == before


def test_a_folder_named_like_composims_but_not_of_its_form_is_refused(tmp_path, cli_here):
    out = closedloop_run(tmp_path)
    (out / ".composim-old.mine").mkdir()
    (out / ".composim-old.mine" / "0").write_bytes(PRECIOUS)
    before = snapshot(tmp_path)
    status, _, err = cli_here("closedloop", "--trials=20", "--out", out, "--force")
    assert_one_error_line(status, err, ".composim-old.mine")
    assert snapshot(tmp_path) == before


# ------------------------------------- 3. --force deletes only what composim names exactly


HOSTILE_NAMES = [
    ".thesis.part",  # the issue's: a hidden file ending in .part
    ".thesis.draft.part",
    ".notes.20240101.part",  # eight characters, but NAME is not a file of the run
    ".results.csv.part",  # a run's name, but no eight-character token
    ".results.csv.0123abcd.tmp",
    "tasks/999.json",  # composim's pattern, not this sweep's task id (five digits)
    "tasks/00006.json",  # five digits, beyond the sweep's 6 tasks
    "trials/part-999.parquet",
    "trials/part-00006.parquet",
    "tasks/.thesis.part",
    "trials/.notes.part",
    "tasks/.999.json.0123abcd.part",  # the temporary name of a file that is not composim's
    "trials/.part-00099.parquet.0123abcd.part",
]


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_force_deletes_no_file_composim_did_not_name(name, tmp_path, cli_here):
    out = sweep_run(tmp_path)
    (out / name).write_bytes(PRECIOUS)
    before = snapshot(tmp_path)
    status, _, err = force_sweep(cli_here, tmp_path, out)
    assert_one_error_line(status, err, f"'{name}'", "even with --force")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("name", [".thesis.part", ".thesis.draft.part"])
def test_force_keeps_a_hidden_part_file_in_any_run(name, tmp_path, cli_here):
    """The issue's reproduction, in a closed-loop run (a paper run is checked the same)."""
    out = closedloop_run(tmp_path)
    (out / name).write_bytes(PRECIOUS)
    status, _, err = cli_here("closedloop", "--trials=20", "--out", out, "--force")
    assert_one_error_line(status, err, f"'{name}'")
    assert (out / name).read_bytes() == PRECIOUS


def test_force_replaces_composims_own_temporary_files(tmp_path, cli_here):
    """Left by writes cut short: each NAME is a file this run writes there."""
    out = sweep_run(tmp_path)
    ours = [
        ".manifest.json.89abcdef.part",
        ".results.csv.0123abcd.part",
        "tasks/.00003.json.0123abcd.part",
        "trials/.part-00002.parquet.abcd0123.part",
        ".config.toml.ab_c12xy.part",  # a version that named them with mkstemp
    ]
    for name in ours:
        (out / name).write_bytes(b"half")
    status, _, err = force_sweep(cli_here, tmp_path, out)
    assert status == 0, err
    assert not [name for name in ours if (out / name).exists()]


def _without_task_count(out: Path) -> None:
    """The manifest as versions that did not record the sweep's task count wrote it."""
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["sweep"]["tasks"]
    (out / "manifest.json").write_text(json.dumps(manifest))


def test_a_sweep_of_a_version_without_its_task_count_is_replaced(tmp_path, cli_here):
    out = sweep_run(tmp_path)
    assert json.loads((out / "manifest.json").read_text())["sweep"]["tasks"] == 6
    _without_task_count(out)
    status, _, err = force_sweep(cli_here, tmp_path, out)
    assert status == 0, err


@pytest.mark.parametrize(
    "record",
    [b'{"task": "00099"}', PRECIOUS, b'{"task": "00007", "config_hash": "0"}'],
    ids=["another record", "not JSON", "another sweep's"],
)
def test_a_sweep_without_its_task_count_keeps_records_that_are_not_its_own(
    record, tmp_path, cli_here
):
    """Without the count, a record is the sweep's only if it holds its own task id and
    the sweep's config hash."""
    out = sweep_run(tmp_path)
    _without_task_count(out)
    name = "tasks/00099.json" if b"00099" in record else "tasks/00007.json"
    (out / name).write_bytes(record)
    before = snapshot(tmp_path)
    status, _, err = force_sweep(cli_here, tmp_path, out)
    assert_one_error_line(status, err, f"'{name}'")
    assert snapshot(tmp_path) == before


def test_resume_removes_only_its_own_temporary_files(tmp_path, cli_here):
    """A killed sweep resumed: the temporary files of its cut-short writes go, and a
    user's hidden `.part` files in its folders stay, byte for byte."""
    out = sweep_run(tmp_path)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["status"] = "incomplete"
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "tasks" / "00003.json").unlink()
    ours = ["tasks/.00003.json.0123abcd.part", ".results.csv.89abcdef.part"]
    mine = ["tasks/.thesis.part", "trials/.notes.part", ".results.csv.mine.part"]
    for name in ours:
        (out / name).write_bytes(b"half")
    for name in mine:
        (out / name).write_bytes(PRECIOUS)
    status, _, err = cli_here("sweep", tmp_path / "s.toml", "--out", out, "--resume")
    assert status == 0, err
    assert not [name for name in ours if (out / name).exists()]
    assert all((out / name).read_bytes() == PRECIOUS for name in mine)


# ------------------------------------------ 2. --example replaces only composim's example


def test_the_example_log_is_as_before(tmp_path, cli_here):
    """Its bytes (and so its numbers) are unchanged, and it is audited as before."""
    path = tmp_path / "example.csv"
    assert cli_here("audit", "--example", path)[0] == 0
    data = path.read_bytes()
    assert data == example_log_text(DEFAULT_SEED).encode("ascii")
    assert hashlib.sha256(data).hexdigest() == EXAMPLE_SHA256
    status, out, err = cli_here(
        "audit", path, "--sigmas", "sigma_p,sigma_v", "--group-by", "regime", "--bootstrap=0"
    )
    assert status == 0 and "rain" in out, err


def test_force_never_replaces_a_log_in_the_examples_format(tmp_path, cli_here):
    """The issue's reproduction: a user's log that begins with the example's header."""
    example = tmp_path / "example.csv"
    assert cli_here("audit", "--example", example)[0] == 0
    mine = tmp_path / "mine.csv"
    header = example.read_bytes().split(b"\n")[0]
    mine.write_bytes(header + b"\n0.0,lab,1,2,3,4,5,6,7,8\n")
    before = snapshot(tmp_path)
    for force in ([], ["--force"]):
        status, _, err = cli_here("audit", "--example", mine, *force)
        assert_one_error_line(status, err, "--example", "not a file composim wrote")
        assert "use --force" not in err, err  # the true reason, not a pointer to --force
    assert snapshot(tmp_path) == before


def test_force_never_replaces_an_example_edited_since(tmp_path, cli_here):
    path = tmp_path / "example.csv"
    assert cli_here("audit", "--example", path)[0] == 0
    data = path.read_bytes()
    edited = data.replace(b"rain", b"snow", 1)
    for changed in (edited, data + b"0.0,lab,1,2,3,4,5,6,7,8\n", data[:-10]):
        path.write_bytes(changed)
        status, _, err = cli_here("audit", "--example", path, "--force")
        assert_one_error_line(status, err, "--example")
        assert path.read_bytes() == changed


def _xattrs_work(path: Path) -> bool:
    try:
        os.setxattr(path, "user.composim.test", b"1")
    except OSError:
        return False
    os.removexattr(path, "user.composim.test")
    return True


def test_force_replaces_composims_example_whatever_seed_wrote_it(tmp_path, cli_here):
    """A copy of an example of seed 7 (no record of its seed) is replaced when --seed
    names the seed that wrote it; composim's own file records its seed (an extended
    attribute, where the file system has them), so --force replaces it with another
    seed's."""
    path = tmp_path / "example.csv"
    assert cli_here("audit", "--example", path, "--seed=7")[0] == 0
    assert path.read_bytes() == example_log_text(7).encode("ascii")
    copy = tmp_path / "copy.csv"
    copy.write_bytes(path.read_bytes())
    status, _, err = cli_here("audit", "--example", copy, "--force")
    assert_one_error_line(status, err, "--example", "byte for byte")
    assert copy.read_bytes() == example_log_text(7).encode("ascii")
    assert cli_here("audit", "--example", copy, "--force", "--seed=7")[0] == 0
    if not _xattrs_work(copy):
        pytest.skip("no extended attributes on this file system")
    assert cli_here("audit", "--example", path, "--force")[0] == 0
    assert path.read_bytes() == example_log_text(DEFAULT_SEED).encode("ascii")


def test_force_replaces_an_empty_file_or_composims_example(tmp_path, cli_here):
    path = tmp_path / "log.csv"
    path.touch()
    for _ in range(2):
        assert cli_here("audit", "--example", path, "--force")[0] == 0
    assert path.read_bytes() == example_log_text(DEFAULT_SEED).encode("ascii")


# --------------------------------------------------- 7. paths the system refuses: one line


def _loop(d: Path) -> Path:
    (d / "loop1").symlink_to(d / "loop2")
    (d / "loop2").symlink_to(d / "loop1")
    return d / "loop1"


def _afile(d: Path) -> Path:
    (d / "afile").write_bytes(PRECIOUS)
    return d / "afile"


PLACES = {
    "a name over 255 bytes": (lambda d: d / ("a" * 300 + ".x"), "File name too long"),
    "a folder name over 255 bytes": (lambda d: d / ("b" * 300) / "x.x", "File name too long"),
    # 246 bytes fit, but not the temporary name 15 bytes longer it is written under
    "a name whose temporary name is too long": (
        lambda d: d / ("c" * 244 + ".x"),
        "File name too long",
    ),
    "a loop of links on the way": (lambda d: _loop(d) / "x.x", "symbolic links"),
    "under a file": (lambda d: _afile(d) / "x.x", "not a directory"),
    "a path of 4 kB": (
        lambda d: d.joinpath(*["d" * 200] * 21, "x.x"),
        "too long",
    ),
}
WRITERS = {
    "trial --rrd": ["trial", "--index=1", "--interface=oracle", "--rrd"],
    "openloop --rrd": ["openloop", "--samples=50", "--rho=0", "--rrd"],
    "closedloop --rrd": ["closedloop", "--trials=20", "--rho=0", "--rrd"],
    "audit --example": ["audit", "--example"],
}


@pytest.mark.parametrize("place", list(PLACES))
@pytest.mark.parametrize("writer", list(WRITERS))
def test_a_file_path_the_system_refuses_is_one_line_before_any_work(
    writer, place, tmp_path, cli_here
):
    make, reason = PLACES[place]
    path = make(tmp_path)
    before = snapshot(tmp_path)
    status, out, err = cli_here(*WRITERS[writer], path, "--force")
    option = WRITERS[writer][-1]
    assert_one_error_line(status, err, option)
    assert reason.lower() in err.lower(), err
    assert out == ""  # refused before the work, whose results go to stdout
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("place", ["a name over 255 bytes", "a loop of links on the way"])
def test_a_sweep_file_the_system_refuses_is_one_line(place, tmp_path, cli_here):
    make, _ = PLACES[place]
    path = make(tmp_path)
    before = snapshot(tmp_path)
    status, _, err = cli_here("sweep", path, "--out", tmp_path / "o")
    assert_one_error_line(status, err, "sweep file")
    assert snapshot(tmp_path) == before


OUT_PLACES = {
    "a name over 255 bytes": lambda d: d / ("a" * 300),
    "a loop of links on the way": lambda d: _loop(d) / "run",
    "under a file": lambda d: _afile(d) / "run",
    "a path too long for its files": lambda d: d.joinpath(*["d" * 200] * 20),
}


def run_command(command: str, d: Path) -> list:
    """The arguments of a small run of `command` that writes a run directory (a sweep
    reads `d/s.toml`)."""
    return {
        "closedloop": ["closedloop", "--trials=20"],
        "sweep": ["sweep", d / "s.toml"],
        "paper": ["paper", "--quick"],
    }[command]


@pytest.mark.parametrize("place", list(OUT_PLACES))
@pytest.mark.parametrize("command", ["closedloop", "sweep", "paper"])
def test_an_out_path_the_system_refuses_is_one_line(command, place, tmp_path, cli_here):
    out = OUT_PLACES[place](tmp_path)
    (tmp_path / "s.toml").write_text(SWEEP)
    before = snapshot(tmp_path)
    argv = run_command(command, tmp_path)
    status, stdout, err = cli_here(*argv, "--out", out)
    assert_one_error_line(status, err, "--out")
    assert stdout == ""
    assert snapshot(tmp_path) == before


def _link_to_a_run(d: Path) -> Path:
    (d / "link").symlink_to(closedloop_run(d))
    return d / "link"


def _dangling(d: Path) -> Path:
    (d / "dangling").symlink_to(d / "nowhere")
    return d / "dangling"


def _someones_directory(d: Path) -> Path:
    (d / "project").mkdir()
    (d / "project" / "notes.txt").write_bytes(PRECIOUS)
    return d / "project"


NOT_FOR_FORCE = {
    "a link to a run": (_link_to_a_run, "symbolic link"),
    "a dangling link": (_dangling, "symbolic link"),
    "a file": (_afile, "regular file"),
    "someone's directory": (_someones_directory, "not a composim run"),
}


@pytest.mark.parametrize("target", list(NOT_FOR_FORCE))
@pytest.mark.parametrize("command", ["closedloop", "sweep", "paper"])
def test_an_out_that_force_would_not_replace_says_why_at_once(command, target, tmp_path, cli_here):
    """Never "use --force" for what --force refuses: the true reason, with or without it."""
    make, reason = NOT_FOR_FORCE[target]
    out = make(tmp_path)
    (tmp_path / "s.toml").write_text(SWEEP)
    before = snapshot(tmp_path)
    argv = run_command(command, tmp_path)
    for force in ([], ["--force"]):
        status, _, err = cli_here(*argv, "--out", out, *force)
        assert_one_error_line(status, err, "--out", reason, "even with --force")
        assert "use --force" not in err and "use --resume" not in err, err
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("flag", ["+i", "+a"])
def test_an_immutable_file_output_is_refused_before_any_work(flag, tmp_path, cli_here):
    path = tmp_path / "t.rrd"
    assert cli_here("trial", "--interface=oracle", "--rrd", path)[0] == 0
    if not _chattr(flag, path):
        pytest.skip("chattr does not work here")
    try:
        before = snapshot(tmp_path)
        status, out, err = cli_here("trial", "--interface=oracle", "--rrd", path, "--force")
        assert_one_error_line(status, err, "--rrd", "immutable or append-only")
        assert out == "" and snapshot(tmp_path) == before
    finally:
        _chattr(flag.replace("+", "-"), path)


@pytest.mark.parametrize("place", ["a name over 255 bytes", "a loop of links on the way"])
@pytest.mark.parametrize("option", ["RUN", "--reference"])
def test_a_check_path_the_system_refuses_is_one_line(option, place, tmp_path, cli_here):
    path = PLACES[place][0](tmp_path)
    argv = ["check", path] if option == "RUN" else ["check", tmp_path, "--reference", path]
    status, out, err = cli_here(*argv)
    assert_one_error_line(status, err, option, PLACES[place][1])
    assert out == ""


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda m: m["files"].update({"../x": None}), "lists '../x', not a file name"),
        (lambda m: m["files"].update({"summary.csv": "abc"}), "'abc' as the SHA-256"),
        (lambda m: m.pop("version"), "no 'version' str"),
        (lambda m: m.update(status="done"), "status is not one of"),
        (None, "is not valid JSON"),
    ],
)
def test_a_damaged_manifest_is_named_in_the_refusal(tmp_path, cli_here, edit, words):
    """A directory refused as not composim's says what of its manifest is wrong."""
    out = tmp_path / "r"
    status, _, err = cli_here("closedloop", "--trials", "50", "--out", out)
    assert status == 0, err
    path = out / "manifest.json"
    if edit is None:
        path.write_text("{")
    else:
        manifest = json.loads(path.read_text())
        edit(manifest)
        path.write_text(json.dumps(manifest))
    status, _, err = cli_here("closedloop", "--trials", "50", "--out", out, "--force")
    assert status == 2 and err.count("\n") == 1, err
    assert "not a composim run" in err and words in err, err
    assert path.exists()  # refused: nothing removed
