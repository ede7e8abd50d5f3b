"""Errors the solver raises on purpose."""


class InputError(ValueError):
    """Input a user can fix: the message names the view or the value at fault."""


class EmptyResult(InputError):
    """The visual hull came out empty: the views or the box are wrong, and the message names the
    cameras to check. The command lines exit with status 3 for it, as for a result they doubt."""


class Cancelled(RuntimeError):
    """The caller's ``cancel()`` returned True; no partial output was kept."""
