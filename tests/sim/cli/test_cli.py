"""The command line's contract on bad input: exit 2, one line `composim: error: ...` on
stderr, no traceback, nothing on stdout and nothing written (SPEC section 7)."""

import json

import pytest

from estimators.interfaces import INTERFACES, PAPER_INTERFACES

# Bad values every command checks the same way. argparse needs `--opt=-x` for negatives.
COMMON = [
    ("--rho=1.5",),  # |rho| > 1
    ("--rho=-1.01",),
    ("--rho=nan",),
    ("--rho=inf",),
    ("--rho=0.1,,0.2",),  # malformed list
    ("--rho=abc",),
    ("--sigma-p=0",),  # sigma <= 0
    ("--sigma-v=-0.2",),
    ("--sigma-p=inf",),
    ("--sigma-v=nan",),
    ("--n-cal=2",),  # n_cal < 3
    ("--seed=-1",),
    ("--seed=1.5",),
    ("--format=xml",),
    ("--no-such-option",),
]
SPECIFIC = {
    "openloop": [
        ("--levels=0,0.5",),  # levels outside (0, 1)
        ("--levels=1",),
        ("--levels=0.5,1.2",),
        ("--levels=0.1,,0.2",),
        ("--levels=abc",),
        ("--samples=0",),  # samples < 1
        ("--samples=-5",),
        ("--samples=inf",),
        ("--interface=oracel",),  # unknown interface
        ("--interface=budget:1.5",),  # RB outside [0, 1]
        ("--interface=budget:nan",),
        ("--interface=oracle,,robust",),
        ("--horizon=nan",),
        ("--horizon=-inf",),
        ("--radius=0",),
    ],
    "calibration": [
        ("--n-cal=25,,50",),
        ("--n-cal=abc",),
        ("--n-cal=-25",),
        ("--reps=0",),
        ("--tolerance=0",),
        ("--tolerance=1.5",),
        ("--test-samples=0",),
        ("--horizon=inf",),
    ],
    "closedloop": [
        ("--alpha=0",),  # alpha outside (0, 1)
        ("--alpha=1",),
        ("--alpha=1.5",),
        ("--alpha=-0.1",),
        ("--alpha=nan",),
        ("--alpha=0.05,,0.1",),
        ("--trials=-5",),  # negative trial count
        ("--trials=0",),
        ("--radius=0",),  # radius <= 0
        ("--radius=-1",),
        ("--engine=foo",),  # unknown engine
        ("--interface=robustt",),
        ("--interface=budget:1.5",),
        ("--max-steps=0",),
        ("--chunk-trials=0",),
    ],
    "trial": [
        ("--index=-1",),  # index outside [0, trials)
        ("--index=30000",),
        ("--index=5", "--trials=5"),
        ("--index=abc",),
        ("--trials=-1",),
        ("--alpha=1",),
        ("--alpha=0",),
        ("--radius=0",),
        ("--interface=foo",),
        ("--interface=budget:1.5",),
        ("--rho=0.1,0.2",),  # trial takes one rho
    ],
}
CASES = [(cmd, args) for cmd in SPECIFIC for args in COMMON + SPECIFIC[cmd]]


@pytest.mark.parametrize("case", CASES, ids=[f"{c} {' '.join(a)}" for c, a in CASES])
def test_bad_input_exits_2_with_one_error_line(case, cli_here, assert_usage_error):
    """Every bad value of every command: exit 2 and one clear line, naming the option."""
    cmd, args = case
    status, out, err = cli_here(cmd, *args)
    assert_usage_error(status, out, err)
    option = args[0].partition("=")[0]
    if option != "--no-such-option":
        assert option in err, err


def test_bad_input_in_a_real_process(cli_many, assert_usage_error):
    """Through `python -m sim.cli` (a sample of the matrix): exit 2, one line, no traceback."""
    sample = [
        ("openloop", "--interface=budget:1.5"),
        ("calibration", "--rho=nan"),
        ("closedloop", "--engine=foo"),
        ("trial", "--index=-1"),
    ]
    for args, (status, out, err) in zip(sample, cli_many(sample), strict=True):
        assert status == 2, args
        assert_usage_error(status, out, err)


@pytest.mark.parametrize("command", ["openloop", "closedloop", "trial"])
def test_unknown_interface_names_valid_ones_and_closest_match(cli, command):
    """An unknown name lists the registered interfaces and suggests the closest one."""
    status, _, err = cli(command, "--interface=robst")
    assert status == 2
    assert "did you mean 'robust'" in err
    for name in ("independence", "oracle", "empirical", "robust", "budget:RB"):
        assert name in err


def test_bad_input_writes_nothing(cli, tmp_path):
    """A run refused for bad input leaves no run directory behind."""
    out = tmp_path / "run"
    status, _, _ = cli("closedloop", "--alpha=2", "--out", str(out))
    assert status == 2 and not out.exists()


def test_no_command_is_a_usage_error(cli):
    """`composim` alone prints help to stderr and exits 2; --version exits 0."""
    status, out, err = cli()
    assert status == 2 and out == "" and "openloop" in err
    status, out, _ = cli("--version")
    assert status == 0 and out.startswith("composim ")


@pytest.mark.parametrize("fmt", ["table", "csv"])
def test_other_formats(cli, fmt):
    """Table and CSV render one line per row (plus header lines) on stdout."""
    status, out, err = cli(
        "openloop",
        "--samples",
        "500",
        "--rho=-0.9,0.9",
        "--interface",
        "oracle,robust",
        "--format",
        fmt,
    )
    assert status == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == (4 + 1 if fmt == "csv" else 4 + 2)
    if fmt == "csv":
        assert lines[0].startswith("rho,") and ",interface," in lines[0]


# ---------------------------------------------------------------- interface words, help text

SMALL = {
    "openloop": ["--samples=50", "--rho=0"],
    "closedloop": ["--trials=20", "--rho=0"],
    "trial": ["--index=1"],
}


def _interfaces_of(command: str, out: str) -> list[str]:
    document = json.loads(out)
    if command == "trial":
        return list(document["interfaces"])
    return list(dict.fromkeys(row["interface"] for row in document["rows"]))


@pytest.mark.parametrize("command", list(SMALL))
def test_all_is_every_registered_interface_and_paper_the_papers_four(command, capsys, cli_here):
    """`all` is the registry, in every command (budget at its documented bound 0.5);
    `paper` is the paper's four; both are named in --help."""
    every = [f"{k}:0.5" if c.takes_parameter else k for k, c in INTERFACES.items() if c.in_all]
    for word, expected in (("all", every), ("paper", list(PAPER_INTERFACES))):
        status, out, err = cli_here(
            command, *SMALL[command], "--interface", word, "--format", "json"
        )
        assert status == 0, err
        names = _interfaces_of(command, out)
        assert sorted(names) == sorted(expected), (word, names)
    assert _interfaces_of(command, cli_here(command, *SMALL[command], "--format=json")[1])[
        :4
    ] == list(PAPER_INTERFACES)
    text = help_text(command)
    assert "all: every one (budget as budget:0.5)" in " ".join(text.split())
    assert "paper: the paper's four" in " ".join(text.split())


def test_trial_default_is_still_the_papers_four(cli_here):
    status, out, err = cli_here("trial", "--index=1", "--format=json")
    assert status == 0, err
    assert _interfaces_of("trial", out) == list(PAPER_INTERFACES)


def help_text(*command: str) -> str:
    from sim.cli import build_parser

    parser = build_parser()
    if not command:
        return parser.format_help()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command[0]]
    return sub.format_help()


COMMAND_NAMES = ["openloop", "calibration", "closedloop", "trial", "paper", "sweep", "audit"]
# words of the code, not of its users ("module" is theirs: their estimator modules)
INTERNAL = ("import", "viz", "sim.", "sim/", "package", "internal", "todo", "None", "argparse")


@pytest.mark.parametrize("command", [None, *COMMAND_NAMES])
def test_help_is_user_facing_text_only(command):
    """No note about the code (its imports, packages, internals), every command listed at
    the top level, and every option that has a default states it."""
    from sim.cli import build_parser

    text = help_text(*([command] if command else []))
    for word in INTERNAL:
        assert word.lower() not in text.lower() if word.islower() else word not in text, word
    if command is None:
        for name in COMMAND_NAMES:
            assert name in text
        return
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    for action in sub._actions:
        if action.default in (None, False) or action.dest == "help":
            continue
        assert f"default {action.default}" in " ".join((action.help or "").split()), action.dest
