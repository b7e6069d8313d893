"""The error raised for bad user input: a setting, flag value, file or dataset the caller can fix.

``tae-stress`` prints a :class:`BadInput`'s message and exits with status 2; any other exception is a bug and shows
its traceback. It is a ``ValueError``, so code that catches ``ValueError`` keeps working.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


class BadInput(ValueError):
    """Bad user input; the message says what was expected, what was given and how to fix it."""


@contextmanager
def user_input() -> Iterator[None]:
    """Treat a ``ValueError`` raised inside as bad input: wrap the checks of values the user gave (building a config
    from command-line flags), not the work done with them, whose ``ValueError`` is a bug."""
    try:
        yield
    except BadInput:
        raise
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
