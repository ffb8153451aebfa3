"""Ctrl-C and SIGTERM during a run that writes a tracks file.

Ctrl-C raises KeyboardInterrupt in the main thread, as Python does;
``terminate_as_exit`` makes SIGTERM (a service manager, scancel, a test)
raise ``Terminated``, a SystemExit of status 128 + 15, so that both unwind
the same way: the tracks file is closed valid (``complete = false``), render
workers are told goodbye and reaped.  ``interrupted_line`` is what the
command then says about the file.  Only the standard library is imported here:
the command modules import it before any of the heavy ones.
"""
from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager


class Terminated(SystemExit):
    """SIGTERM (or another signal ``signum``) received: exit status 128 + signum."""

    def __init__(self, signum: int = signal.SIGTERM) -> None:
        super().__init__(128 + int(signum))
        self.signum = int(signum)


def raise_terminated(signum, _frame) -> None:
    """A signal handler: raise ``Terminated`` for ``signum``."""
    raise Terminated(signum)


@contextmanager
def terminate_as_exit():
    """SIGTERM raises ``Terminated`` in the main thread while in the block (off the
    main thread, signals are left as they are); the previous handler comes back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    previous = signal.signal(signal.SIGTERM, raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def file_state(path: str | os.PathLike[str]) -> tuple[int, int, int] | None:
    """What tells whether ``path`` was written since (an atomic rewrite is a new
    file): its inode, size and modification time; None where there is none."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def interrupted_line(out: str | os.PathLike[str], before: tuple[int, int, int] | None, resume: bool) -> str:
    """The one line a run into the tracks file ``out`` says when it is interrupted:
    the frames the file holds and how to go on; ``before``: ``file_state(out)``
    when the run started (a file the run never wrote is not reported as its)."""
    from common.errors import FormatError
    from common.tracks import load_tracks

    again = "run the same command again" if resume else "run the same command with --resume"
    if file_state(out) == before:
        if before is None:
            return f"interrupted before the first frame: {out} was not written"
        return f"interrupted before the first frame: {out} was left as it was"
    try:
        tracks = load_tracks(out)
    except (FormatError, OSError) as e:
        return f"interrupted: {e}"
    if not len(tracks):
        return f"interrupted before the first frame: {out} holds no frame; {again} to start"
    return (f"interrupted after frame {int(tracks.frames[-1])}: {out} holds {len(tracks)} frames; "
            f"{again} to go on")
