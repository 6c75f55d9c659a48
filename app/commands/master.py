"""``teleop master``: the operator-side daemon (flags and run in ``master.daemon``)."""

from master.daemon import add_arguments, run

__all__ = ["add_arguments", "run"]
