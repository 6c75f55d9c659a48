"""One module per ``teleop`` subcommand: ``add_arguments(parser)`` and ``run(args) -> int``
(``app.cli.COMMANDS`` lists them)."""
