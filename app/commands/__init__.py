"""One module per ``teleop`` subcommand: ``add_arguments(parser)`` and ``run(args) -> int``
(``app.cli.COMMANDS`` lists them); below, what the daemon commands share."""

from __future__ import annotations


def run_role(role_type, cfg, args) -> int:
    """``run`` of a daemon command (``teleop master``, ``teleop slave``): print the resolved config ``cfg`` with
    ``--print-config``, else run a fresh ``role_type()`` on it in the daemon skeleton (app.daemon)."""
    from app.daemon import print_config, run_daemon

    if args.print_config:
        return print_config(cfg)
    return run_daemon(role_type(), cfg, args.json)
