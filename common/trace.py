"""Timestamps of each request on both sides of the socket, for finding where a
distributed iteration's time goes.

``--trace DIR`` (``phalanx track`` or ``coordinator`` with workers,
``phalanx worker``, ``phalanx bench --end-to-end --workers N``) makes the
coordinator and its render workers keep (time, event, request id) marks in
memory and write them, when each closes, to ``DIR/<role>-<pid>.jsonl`` (one
JSON list per line); local workers get the flag from their coordinator.  The
clock is ``time.perf_counter`` (CLOCK_MONOTONIC on Linux, one clock for every
process of a machine), so the marks of local workers and their coordinator
line up; ``python -m coordinator.bench.trace_report DIR`` splits each
request's round trip into its steps.  Off (the default), ``mark`` is one
attribute test.  The marks stay in memory until then (about 100 bytes each, a
few a request: some megabytes for a minute of tracking at 30 frames/s), so
this is for runs of minutes, not for a service left running.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

__all__ = ["Trace", "trace_to", "trace_dir"]

# where a Trace made without a directory writes: set by `phalanx worker --trace`,
# whose server makes its Trace itself
_default_dir: Path | None = None


def trace_to(where: str | os.PathLike[str] | None) -> None:
    """Make every later ``Trace(role)`` of this process without a directory write to ``where`` (None: off)."""
    global _default_dir
    _default_dir = Path(where) if where else None


def trace_dir() -> Path | None:
    """The directory of :func:`trace_to`, None when off."""
    return _default_dir


class Trace:
    def __init__(self, role: str, where: str | os.PathLike[str] | None = None) -> None:
        where = Path(where) if where else _default_dir
        self.enabled = where is not None
        self.path = where / f"{role}-{os.getpid()}.jsonl" if where is not None else None
        self.rows: list[tuple] = []

    def mark(self, event: str, req: int = 0, t: float | None = None, last: int | None = None) -> None:
        """Mark ``event`` of request ``req`` (``last``: a call's last request id)."""
        if self.enabled:
            row = (time.perf_counter() if t is None else t, event, int(req))
            self.rows.append(row if last is None else (*row, int(last)))

    def close(self) -> None:
        """Write the marks (once; nothing when tracing is off).  A trace that cannot
        be written is reported on stderr, never raised: it must not keep the
        process from closing its sockets, nor replace the error it is closing on."""
        if not self.enabled or self.path is None:
            return
        self.enabled = False
        from common.atomic import atomic_write_bytes

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(self.path, "".join(json.dumps(r) + "\n" for r in self.rows).encode())
        except OSError as e:
            print(f"trace: cannot write {self.path}: {e}", file=sys.stderr)
