"""Timestamps of each request on both sides of the socket, for finding where a
distributed iteration's time goes.

With ``PHALANX_TRACE=DIR`` in its environment, every coordinator and render
worker process keeps (time, event, request id) marks in memory and writes them,
when it closes, to ``DIR/<role>-<pid>.jsonl`` (one JSON list per line).  The
clock is ``time.perf_counter`` (CLOCK_MONOTONIC on Linux, one clock for every
process of a machine), so the marks of local workers and their coordinator
line up; ``python -m coordinator.bench.trace_report DIR`` splits each request's
round trip into its steps.  Unset (the default), ``mark`` is one attribute test.
The marks stay in memory until then (about 100 bytes each, a few a request:
some megabytes for a minute of tracking at 30 frames/s), so this is for runs
of minutes, not for a service left running.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

__all__ = ["Trace", "TRACE_ENV"]

TRACE_ENV = "PHALANX_TRACE"


class Trace:
    def __init__(self, role: str) -> None:
        where = os.environ.get(TRACE_ENV)
        self.enabled = bool(where)
        self.path = Path(where) / f"{role}-{os.getpid()}.jsonl" if where else None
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
            print(f"{TRACE_ENV}: cannot write {self.path}: {e}", file=sys.stderr)
