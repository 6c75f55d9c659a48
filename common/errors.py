"""The one error type every layer raises for bad input a user can fix.

It lives at the bottom of ``common`` so that science, wire, protocol and I/O modules can raise it
without importing the CLI above them; the ``teleop`` entry point (``app.cli``) catches it and prints
one line, exit code 2 (or the error's own ``exit_code``)."""

# Exit code of a daemon that cannot start because its log's filesystem is full (sysexits.h EX_CANTCREAT:
# "a (user specified) output file cannot be created"). The shipped systemd units list it in
# RestartPreventExitStatus=: restarting every RestartSec cannot help until someone frees space.
EXIT_NO_SPACE = 73


class UserError(Exception):
    """Bad input a user can fix (config, file, flag, key). Printed without a traceback; exit code 2."""

    exit_code = 2


class NoSpaceError(UserError):
    """The log cannot be started: its filesystem is full (or below ``run.log_min_free_mb``). Exit code
    :data:`EXIT_NO_SPACE`."""

    exit_code = EXIT_NO_SPACE
