"""The library's error for bad input: a file, field, flag or parameter that is not what was expected.

Every check of user input raises ``InputError`` (or a subclass: ``objects.MeshError``, ``logs.LogError``)
with a one-line message naming what was wrong and what was expected. The command line turns these into one
line on stderr; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad input; the message names the file, field or parameter and what was expected."""
