"""The one error type every layer raises for bad input a user can fix.

It lives at the bottom of ``common`` so that science, wire, protocol and I/O modules can raise it
without importing the CLI above them; the ``teleop`` entry point (``app.cli``) catches it and prints
one line, exit code 2."""


class UserError(Exception):
    """Bad input a user can fix (config, file, flag, key). Printed without a traceback; exit code 2."""
