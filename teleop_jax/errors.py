"""Errors that the CLI reports as one line (a user's mistake), not as a traceback."""


class UserError(ValueError):
    """Bad input: a wrong flag, file, shape, value, or a diverging rollout the user asked for."""
