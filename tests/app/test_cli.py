"""app.cli, the ``teleop`` dispatcher: every command is listed and loads, only the chosen one is imported,
usage errors and unknown commands exit 2, and each kind of failure becomes its one line (a user error or
an OS refusal exit 2, a missing extra named, a bug exit 70 with the traceback on request)."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
import tomllib
import types
from pathlib import Path

import pytest

from app import cli
from app.cli import COMMANDS, check_output, load_command, main
from common.errors import UserError

ROOT = Path(__file__).resolve().parents[2]


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name, (_mod, hlp) in COMMANDS.items():
        assert name in out and hlp[:30] in out, name


def test_help_lists_subcommands(capsys):
    assert main([]) == 2
    text = capsys.readouterr().out
    for name in ("sim", "table", "sweep-b"):
        assert name in text


def test_unknown_command_is_a_one_line_usage_error(capsys):
    assert main(["teleport"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid choice: 'teleport'" in err and "see teleop --help" in err


def test_version(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("teleop (waveteleop) ") and out.strip().split()[-1][0].isdigit()
    with open(ROOT / "pyproject.toml", "rb") as fh:
        assert cli.version() == tomllib.load(fh)["project"]["version"]


def test_every_command_module_loads_and_every_module_is_a_command():
    for name in COMMANDS:
        mod = load_command(name)
        assert mod.__name__ == f"app.commands.{COMMANDS[name][0]}"
        assert callable(mod.add_arguments) and callable(mod.run), name
    modules = {p.stem for p in (ROOT / "app" / "commands").glob("*.py") if p.stem != "__init__"}
    assert modules == {m for m, _ in COMMANDS.values()}  # no command module left out of the dispatcher
    with pytest.raises(KeyError):
        load_command("teleport")


def test_only_the_chosen_command_is_imported():
    """A slow or optional import (matplotlib, zenoh) never taxes another command."""
    code = ("import sys; from app.cli import build_parser; build_parser(['synth']); "
            "print(sorted(m for m in sys.modules if m.startswith('app.commands.')), 'zenoh' in sys.modules, "
            "'matplotlib' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["['app.commands.synth']", "False", "False"]


def _fails_with(exc: BaseException):
    def run(_args):
        raise exc

    return types.SimpleNamespace(add_arguments=lambda p: None, run=run)


@pytest.mark.parametrize("exc, rc, want", [
    (UserError("bad\nthing"), 2, "teleop boom: error: bad; thing"),
    (PermissionError(errno.EACCES, "Permission denied", "/root/x.png"), 2,
     "teleop boom: error: /root/x.png: permission denied"),
    (OSError(errno.ENOSPC, "No space left on device"), 2, "teleop boom: error: no space left on device"),
    (ModuleNotFoundError("no matplotlib", name="matplotlib"), 2,
     "this needs matplotlib: pip install 'waveteleop[plot]'"),
    (ModuleNotFoundError("no foo", name="foo"), 70, "internal error: ModuleNotFoundError: no foo"),
    (ZeroDivisionError("deliberate"), 70, "internal error: ZeroDivisionError: deliberate (a bug;"),
    (KeyboardInterrupt(), 130, ""),
])
def test_each_failure_is_one_line_with_its_exit_code(monkeypatch, capsys, exc, rc, want):
    monkeypatch.delenv("TELEOP_DEBUG", raising=False)
    monkeypatch.setitem(COMMANDS, "boom", ("boom", "fails on purpose"))
    monkeypatch.setattr(cli, "load_command", lambda name: _fails_with(exc))
    assert main(["boom"]) == rc
    err = capsys.readouterr().err
    assert want in err and err.count("\n") == (1 if want else 0), err


def test_check_output_refuses_before_the_work(tmp_path):
    check_output(tmp_path / "ok.json")  # a writable directory: fine
    for path, msg in ((tmp_path, "is a directory"), (tmp_path / "nodir" / "x.json", "does not exist"),
                      ("/proc/x.json", "--out /proc/x.json")):
        with pytest.raises(UserError, match=msg):
            check_output(path, "--out")


def test_installed_teleop_exits_2_with_one_clean_line(tmp_path):
    exe = shutil.which("teleop", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the teleop console script is not installed in this venv")
    f = tmp_path / "m.toml"
    f.write_text("[control]\nb = nan\n")
    r = subprocess.run([exe, "master", "--config", str(f), "--insecure", "--sigma-fixed", "0"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "control: b must be > 0" in r.stderr, r.stderr


def test_python_dash_m_common_cli_refuses_cleanly(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text("[control]\nb = nan\n")
    r = subprocess.run([sys.executable, "-m", "app.cli", "master", "--config", str(f), "--insecure",
                        "--sigma-fixed", "0"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr


def test_an_internal_error_is_one_line_unless_debugging(tmp_path):
    """A bug (here: a module that raises) is one line and exit 70; TELEOP_DEBUG=1 shows the traceback."""
    code = ("import sys, importlib; from app import cli; cli.COMMANDS['boom'] = ('boom', 'x'); "
            "cli.load_command = lambda name: importlib.import_module('tests._boom'); "
            "sys.argv = ['teleop', 'boom']; cli.console()")
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "__init__.py").write_text("")
    (tmp_path / "tests" / "_boom.py").write_text("def add_arguments(p):\n    pass\n\n"
                                                 "def run(a):\n    raise ZeroDivisionError('deliberate')\n")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}"}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 70 and "internal error: ZeroDivisionError: deliberate" in r.stderr
    assert "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                       env={**env, "TELEOP_DEBUG": "1"})
    assert "Traceback" in r.stderr
