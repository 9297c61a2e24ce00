"""The library's error for bad input: a file, field, flag or parameter that is not what was expected.

Every check of user input raises ``InputError`` (or a subclass: ``objects.MeshError``, ``logs.LogError``,
``ArgumentError``) with a one-line message naming what was wrong and what was expected. The command line
turns these into one line on stderr (exit status 2 for ``ArgumentError``, as for argparse's usage errors,
1 for bad data); anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

__all__ = ["ArgumentError", "InputError", "open_input"]


class InputError(ValueError):
    """Bad input; the message names the file, field or parameter and what was expected."""


class ArgumentError(InputError):
    """A command-line flag (or the parameter it sets) outside what is accepted: a usage error."""


def open_input(path: str | Path, what: str, expected: str, error: type[InputError] = InputError) -> BinaryIO:
    """``path`` opened for binary reading, after telling a missing file, a directory, an unreadable file and
    an empty (0 bytes) one apart: ``error`` names ``what`` (``"log file"``), the path and, for a directory,
    the ``expected`` kind of file."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{what} {str(path)!r} is a directory; expected {expected}")
    if not path.exists():
        raise error(f"{what} {str(path)!r} does not exist")
    try:
        f = path.open("rb")
        try:
            empty = f.read(1) == b""
        except OSError:
            f.close()
            raise
    except OSError as exc:
        raise error(f"{what} {str(path)!r} cannot be read ({exc.strerror or exc})") from exc
    if empty:
        f.close()
        raise error(f"{what} {str(path)!r} is empty (0 bytes)")
    f.seek(0)
    return f
