"""The one error type the CLI turns into a one-line message and exit status 2."""


class UserError(Exception):
    """Bad input from the user (arguments, files, URLs): reported in one line, exit status 2."""
