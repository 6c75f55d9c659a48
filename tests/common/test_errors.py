"""common.errors: the one user-error type sits at the bottom (it imports nothing of the project), every
layer raises it, and the entry point turns any of them into one line and exit 2."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from common.errors import UserError

ROOT = Path(__file__).resolve().parents[2]


def test_it_imports_nothing_of_the_project():
    tree = ast.parse((ROOT / "common" / "errors.py").read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
    assert issubclass(UserError, Exception) and not issubclass(UserError, (OSError, ValueError))


def test_lower_layers_raise_it_and_the_entry_prints_one_line(tmp_path, capsys):
    from app.cli import main
    from common.io.runconfig import LinkConfig, emulator
    from common.wire.packet import load_key

    with pytest.raises(UserError, match="cannot read key file"):  # wire
        load_key(tmp_path / "nope.hex")
    with pytest.raises(UserError, match="link.emulate_delay"):  # I/O adapters
        emulator(LinkConfig(emulate_delay="warp:9"))
    assert main(["slave", "--emulate-delay", "warp:9", "--insecure", "--echo-bind", "", "--log",
                 str(tmp_path / "s.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("teleop slave: error: link.emulate_delay: ") and err.count("\n") == 1
