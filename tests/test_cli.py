import subprocess
import sys

import bevad
from bevad.cli import SUBCOMMANDS, build_parser, main


def test_help_lists_subcommands(capsys):
    parser = build_parser()
    text = parser.format_help()
    for name in SUBCOMMANDS:
        assert name in text


def test_version_console_script():
    out = subprocess.run(
        [sys.executable, "-m", "bevad.cli", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"bevad {bevad.__version__}"


def test_contract_command(capsys):
    assert main(["contract", "--cameras", "2", "--height", "8", "--width", "16"]) == 0
    out = capsys.readouterr().out
    assert "obs.images" in out and "[2, 3, 8, 16]" in out and "uint8" in out
