"""The `sitl-ctl` command as a stranger first meets it: a fast top-level --help, and a --help
with runnable examples on every command."""
from __future__ import annotations

import subprocess
import sys

import click
import pytest
from click.testing import CliRunner

from sitl_ctl.cli import COMMANDS, main


def test_top_level_help_imports_no_command():
    """Listing the commands must not load numba, pymavlink or numpy (seconds of start-up)."""
    code = ("import sys; from sitl_ctl.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in ('numba', 'numpy', 'pymavlink', 'scipy', 'matplotlib') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"
    for name in COMMANDS:
        assert name in r.stdout


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_examples_and_no_internal_references(name):
    cmd = main.get_command(None, name)
    assert isinstance(cmd, click.Command) and cmd.name == name
    text = CliRunner().invoke(main, [name, "--help"]).output
    assert "Examples:" in text, text
    examples = [ln.strip() for ln in text.split("Examples:")[1].splitlines() if ln.strip().startswith("sitl-ctl")]
    assert examples and all(e.split()[1] in COMMANDS for e in examples)
    assert "issue" not in text.lower() and "DESIGN" not in text and "STYLE" not in text
