"""The exceptions a user can act on: a file's format, the service, a missing extra."""
from __future__ import annotations

import os


class FormatError(ValueError):
    """A file does not follow its documented format.

    ``path`` is the offending file, ``field`` the field (a dotted path into the
    file, ``None`` when the file as a whole is at fault) and ``line`` the
    1-based line for line-oriented formats.  The message names all of them so
    that a user who only sees the traceback knows what to fix, e.g.
    ``seq/sequence.toml: field 'num_frames': expected a positive integer, got -3``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        field: str | None,
        message: str,
        line: int | None = None,
    ) -> None:
        self.path = os.fspath(path)
        self.field = field
        self.line = line
        self.reason = message
        where = self.path if line is None else f"{self.path}: line {line}"
        what = "" if field is None else f" field '{field}':"
        super().__init__(f"{where}:{what} {message}")

    def __reduce__(self):  # keep the attributes across pickling (multiprocessing)
        return (type(self), (self.path, self.field, self.reason, self.line))


class ServiceError(RuntimeError):
    """The distributed service cannot go on, for a reason the user can act on:
    the expected workers did not register, no camera answered, no worker is
    left, the libzmq at hand cannot do CURVE."""


class MissingExtra(RuntimeError):
    """An optional part of phalanx (``pip install 'phalanx[NAME]'``) that a command
    needs is not installed, or is too old; the message names the install command."""
