"""What the integration tests share (helpers that are not fixtures: faultlib.py)."""

from __future__ import annotations

import pytest

from tests.integration.faultlib import write_table


@pytest.fixture
def table(tmp_path):
    """A hand-made gain table (faultlib.write_table): (10, 0) up to 50 ms, (B_HI, SIGMA_HI) from 80 to
    400 ms; the master must follow it."""
    return write_table(tmp_path / "table.json")
