"""Progress for long work: a bar on a terminal, a line every few seconds in a log file."""
from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Callable, TypeVar

import click

T = TypeVar("T")


def progress(items: Iterable[T], total: int, label: str, enabled: bool = True,
             log: Callable[[str], None] | None = None, every_s: float = 10.0) -> Iterator[T]:
    """Yield ``items``; show how far along they are on stderr."""
    if not enabled:
        yield from items
        return
    if sys.stderr.isatty():
        with click.progressbar(items, length=total, label=label, show_pos=True, file=sys.stderr) as bar:
            yield from bar
        return
    say = log or (lambda m: click.echo(m, err=True))
    t0 = last = time.monotonic()
    done = 0
    for item in items:
        yield item
        done += 1
        now = time.monotonic()
        if now - last >= every_s or done == total:
            rate = done / max(now - t0, 1e-9)
            eta = (total - done) / rate if rate > 0 else float("inf")
            say(f"{label}: {done}/{total} ({100 * done / max(total, 1):.0f}%), {rate:.2f}/s, "
                f"about {eta / 60:.1f} min left")
            last = now
