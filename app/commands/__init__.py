"""One module per ``teleop`` subcommand: ``add_arguments(parser)`` and ``run(args) -> int``
(``app.cli.COMMANDS`` lists them); below, what the daemon commands share."""

from __future__ import annotations

import signal
import threading
from dataclasses import replace


def run_role(role_type, cfg, args) -> int:
    """``run`` of a daemon command (``teleop master``, ``teleop slave``): print the resolved config ``cfg`` with
    ``--print-config``, else run a fresh ``role_type()`` on it in the daemon skeleton (app.daemon)."""
    from app.daemon import print_config, run_daemon

    if args.print_config:
        return print_config(cfg)
    return run_daemon(role_type(), cfg, args.json)


def add_output_arguments(p, out: str, out_help: str | None, plot_help: str, json_help: str) -> None:
    """The outputs of a sweep command (``teleop table``, ``teleop sweep-b``): ``--out`` JSON (default ``out``),
    ``--plot`` PNG and ``--json`` (print the result)."""
    p.add_argument("--out", metavar="JSON", default=out, help=out_help)
    p.add_argument("--plot", metavar="PNG", help=plot_help)
    p.add_argument("--json", action="store_true", help=json_help)


def check_outputs(args) -> None:
    """Refuse, before the sweep, an ``--out`` or (when given) ``--plot`` path that cannot be written
    (``app.cli.check_output``)."""
    from app.cli import check_output

    check_output(args.out, "--out")
    if args.plot:
        check_output(args.plot, "--plot")


def operator_and_wall(args, op, wall):
    """The operator profile and wall after the scenario flags that are present: ``--task`` (replaces both),
    then ``--force`` (N), ``--operator``, ``--period`` (s) and ``--wall-stiffness`` (N/m), ``--wall-damping``
    (N s/m), ``--wall-position`` (m). Flags a command does not define count as absent.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed flags.
    op : OperatorProfile
        The operator before the flags.
    wall : Wall
        The wall before the flags.

    Returns
    -------
    tuple of (OperatorProfile, Wall)
    """
    if getattr(args, "task", None):
        from common.science.tasks import task

        op, wall = task(args.task).operator, task(args.task).wall
    for name, key in (("force", "amplitude"), ("operator", "kind"), ("period", "period")):
        if getattr(args, name, None) is not None:
            op = replace(op, **{key: getattr(args, name)})
    for name, key in (("wall_stiffness", "stiffness"), ("wall_damping", "damping"), ("wall_position", "position")):
        if getattr(args, name, None) is not None:
            wall = replace(wall, **{key: getattr(args, name)})
    return op, wall


class SignalStop:
    """SIGINT and SIGTERM end a long-running command cleanly: they set :attr:`stop` and name themselves in
    :attr:`reason`; :meth:`restore` puts the previous handlers back (call it in a ``finally``).

    Parameters
    ----------
    reason : str
        The reason reported when no signal came (e.g. ``"duration reached"``).
    """

    def __init__(self, reason: str = "duration reached"):
        self.stop = threading.Event()
        self.reason = reason
        self._old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum, _frame) -> None:
        self.reason = signal.Signals(signum).name
        self.stop.set()

    def restore(self) -> None:
        """Reinstall the handlers that were there before."""
        for s, h in self._old.items():
            signal.signal(s, h)
