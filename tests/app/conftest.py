"""What the app's tests share: the real ``teleop`` entry run in-process, and the check that a
refusal is one clean line (exit 2) that names the problem and starts nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main


@pytest.fixture
def teleop(capsys):
    """``teleop(*argv)`` -> (exit code, stdout, stderr) of ``app.cli.main`` (argparse exits included)."""

    def run(*argv: str) -> tuple[int, str, str]:
        rc = main([str(a) for a in argv])
        cap = capsys.readouterr()
        return rc, cap.out, cap.err

    return run


@pytest.fixture
def refused(teleop):
    """``refused(argv, match, log=None)``: the command exits 2 with ``match`` in one stderr line, no
    traceback, and (given ``log``) no log file was created. Returns the stderr."""

    def check(argv: list, match: str, log: Path | None = None) -> str:
        rc, _out, err = teleop(*argv)
        assert rc == 2, err
        assert match in err, err
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        if log is not None:
            assert not log.exists(), "a refused daemon must not start logging"
        return err

    return check


@pytest.fixture
def refused_file(tmp_path, refused):
    """``refused_file(argv, text, match, name="input", daemon=True)``: the command ``argv``, where ``{file}``
    stands for a file ``name`` holding ``text``, is refused naming ``match``; a daemon (``daemon``) runs for
    0.2 s with a log in ``tmp_path`` and must be refused before the log exists. Returns (stderr, the file)."""

    def check(argv: list, text: str, match: str, name: str = "input", daemon: bool = True) -> tuple[str, Path]:
        f = tmp_path / name
        f.write_text(text)
        argv = [a.replace("{file}", str(f)) for a in argv]
        log = tmp_path / "daemon.mcap" if daemon else None
        if daemon:
            argv += ["--duration", "0.2", "--log", str(log)]
        return refused(argv, match, log), f

    return check
