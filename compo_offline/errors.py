"""The base of every error a user can fix; the CLI prints its message on one line."""


class UserError(ValueError):
    """Bad input: the message says what is wrong and what is valid."""
