"""Every `deviloc-jax` command has --help and is reachable from the console script."""
import subprocess
import sys

import pytest

from deviloc_jax.cli import COMMANDS, main


def test_top_level_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name, _ in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", [n for n, _ in COMMANDS])
def test_each_command_has_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    assert "usage: deviloc-jax " + name in capsys.readouterr().out


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "deviloc_jax.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "crosscheck" in out.stdout
