"""The errors the CLI prints on one line, without a traceback."""


class UserError(ValueError):
    """Bad input: the message says what is wrong and what is valid (exit 2)."""


class ReportedError(Exception):
    """A failure that is not the input's fault yet needs no traceback: a dead worker (exit 1)."""
