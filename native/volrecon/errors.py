"""Errors the solver raises on purpose."""


class InputError(ValueError):
    """Input a user can fix: the message names the view or the value at fault."""


class Cancelled(RuntimeError):
    """The caller's ``cancel()`` returned True; no partial output was kept."""
