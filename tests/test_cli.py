import argparse
import subprocess
import sys

import pytest

import bevad
from bevad.cli import SUBCOMMANDS, build_parser, main

#: heavy modules that ``bevad --help`` / ``--version`` must not import (they cost seconds).
HEAVY = ("torch", "tensordict", "torchrl", "numpy", "omegaconf", "recipes", "navsim_adapter")


def test_help_lists_subcommands(capsys):
    parser = build_parser()
    text = parser.format_help()
    for name, (_, help_line) in SUBCOMMANDS.items():
        assert name in text
        assert help_line.split()[0] in text


def _heavy_modules_after(code: str) -> list[str]:
    # A fresh interpreter: the test process itself has torch loaded long ago.
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys; print(' '.join(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        check=True,
    )
    loaded = out.stdout.split()
    return [m for m in loaded if m.split(".")[0] in HEAVY]


def test_importing_the_cli_and_help_import_nothing_heavy():
    assert _heavy_modules_after("import bevad.cli") == []
    help_code = (
        "import contextlib, io, bevad.cli\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try:\n        bevad.cli.main(['--help'])\n"
        "    except SystemExit:\n        pass\n"
    )
    assert _heavy_modules_after(help_code) == []


def test_a_subcommand_imports_only_its_own_module():
    loaded = _heavy_modules_after("import bevad.cli; bevad.cli.build_parser('leaderboard')")
    assert "navsim_adapter.cli" in loaded
    assert not [m for m in loaded if m.split(".")[0] in ("recipes", "torchrl")]


@pytest.mark.parametrize("name", list(SUBCOMMANDS))
def test_the_table_help_matches_the_modules_own(name):
    # The placeholder shown by `bevad --help` and the real parser must say the same thing.
    parser = build_parser(name)
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in action._choices_actions}
    assert helps[name] == SUBCOMMANDS[name][1]
    assert action.choices[name].get_default("func") is not None


def test_an_unknown_subcommand_is_refused_with_the_choices(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["trian"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'trian'" in err and "train" in err


def test_version_console_script():
    out = subprocess.run(
        [sys.executable, "-m", "bevad.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"bevad {bevad.__version__}"


def test_verbose_before_the_command_still_finds_it(capsys):
    assert main(["-v", "contract", "--cameras", "1", "--height", "4", "--width", "4"]) == 0
    assert "obs.images" in capsys.readouterr().out


def test_contract_command(capsys):
    assert main(["contract", "--cameras", "2", "--height", "8", "--width", "16"]) == 0
    out = capsys.readouterr().out
    assert "obs.images" in out and "[2, 3, 8, 16]" in out and "uint8" in out
