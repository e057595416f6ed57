"""Errors a user can fix. The CLI prints these as one line and exits non-zero, no traceback."""


class UserError(Exception):
    """Bad input or an expected failure: the message says what is wrong and how to fix it."""

    exit_code = 2


class ConfigError(UserError):
    """A configuration or scenario file is missing, malformed or holds a bad value."""


class DataError(UserError):
    """A dataset folder, checkpoint or other input file cannot be used as it is."""
