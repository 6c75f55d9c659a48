"""What the command modules' tests share: the real ``teleop`` entry run in-process, and the check that a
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
