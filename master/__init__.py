"""Operator side: master daemon, sigma table and the offline sweeps that build it."""

from pathlib import Path

# The σ table built for the default scenario (`teleop table` with its defaults); package data, so it ships in
# the wheel. `teleop master --table default` and `teleop experiment` use it.
DEFAULT_TABLE = Path(__file__).resolve().with_name("table_default.json")
