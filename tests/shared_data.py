"""Where the real RTT traces live: ``../shared/data/rtt`` from the repo root (one more level up when the
repo is a git worktree). Tests that need them skip with a reason when absent, and fail under CI."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IN_CI = os.environ.get("CI", "").lower() not in ("", "0", "false", "no")


def rtt_data() -> Path:
    for cand in (ROOT / ".." / "shared" / "data" / "rtt", ROOT / ".." / ".." / "shared" / "data" / "rtt"):
        if cand.is_dir():
            return cand
    if IN_CI:
        pytest.fail("real RTT traces (../shared/data/rtt) missing under CI")
    pytest.skip("real RTT traces (../shared/data/rtt) not present")
