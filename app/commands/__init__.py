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
