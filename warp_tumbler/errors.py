"""Errors in what the user asked for: printed without a traceback by the CLI, exit code 2."""


class UserError(Exception):
    """A bad file, option or request; the message says what and how to fix it."""
