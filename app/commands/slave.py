"""``teleop slave``: the robot-side daemon (flags and run in ``slave.daemon``)."""

from slave.daemon import add_arguments, run

__all__ = ["add_arguments", "run"]
