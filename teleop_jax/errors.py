"""Errors that the CLI reports as one line (a user's mistake), not as a traceback.

`UserError` is the one error type of the library's checks: bad flags, files, shapes, values, a
configuration that cannot work, or a diverging rollout the user asked for. Everything else that
escapes a command is a bug and is reported as one (`teleop_jax.cli`). File-system errors
(`OSError`) are converted to `UserError` once, where a file is opened (`teleop_jax.io`).
"""


class UserError(ValueError):
    """Bad input: a wrong flag, file, shape, value, or a diverging rollout the user asked for."""


def os_error(action: str, path, err: OSError) -> UserError:
    """A one-line `UserError` for an `OSError` met while `action` ("read", "write", ...) on `path`."""
    text = str(err).strip()
    reason = err.strerror or (text.splitlines()[0] if text else type(err).__name__)
    return UserError(f"cannot {action} {path}: {reason}")
