"""``phalanx watch``: a live session's rate, latency and losses, as its poses come.

A SUB socket on ``phalanx live``'s ``--publish`` address; every ``interval_s``
one line: poses received, the rate over that interval, the latency
(``latency_s`` of the poses: first camera-frame in to pose out) median and 99th
percentile, the frames tracked without a camera, and the frame groups the
tracker dropped while behind (its own count, carried in every pose).  A message
that is not a pose or end message (docs/live.md) is counted and skipped.  It
stops at the session's end message, after ``count`` poses, or on Ctrl-C, with
a summary line over the whole watch.  ``on_message`` is handed every pose and
the end message as they come (``phalanx watch --rerun``: into the viewer,
``coordinator.evaluation.viewer.LiveLogger``); a pose it refuses with
MessageError counts as a bad message.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np


@dataclass
class WatchStats:
    poses: int = 0
    bad_messages: int = 0
    incomplete: int = 0  # poses with a camera missing
    groups_dropped: int = 0  # the tracker's own count, from the last pose
    latencies: list[float] = field(default_factory=list)
    first_at: float | None = None
    last_at: float | None = None
    end: dict | None = None

    def line(self, since: int = 0, seconds: float | None = None) -> str:
        """The figures of the poses from index ``since`` on (``seconds``: the window's length)."""
        lat = np.asarray(self.latencies[since:], dtype=float) * 1e3
        n = len(lat)
        intervals = n  # poses a window of ``seconds`` received
        if seconds is None:  # the whole watch: the intervals between its first and last pose
            seconds = (self.last_at - self.first_at) if self.first_at is not None and n > 1 else 0.0
            intervals = n - 1
        rate = f"{intervals / seconds:.1f}" if seconds and seconds > 0 else "-"
        latency = (f"latency p50 {np.percentile(lat, 50):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms"
                   if n else "latency -")
        return (f"{self.poses} poses ({rate} frames/s), {latency}, {self.incomplete} without a camera, "
                f"{self.groups_dropped} frame groups dropped by the tracker, {self.bad_messages} bad messages")


def watch(address: str, interval_s: float = 1.0, count: int | None = None, timeout_s: float | None = None,
          echo: Callable[[str], None] = print,
          on_message: Callable[[dict], None] | None = None) -> WatchStats:
    """Watch ``address`` until the end message, ``count`` poses, ``timeout_s``
    without a message, or Ctrl-C; returns what it saw."""
    import zmq

    from coordinator.live.messages import MessageError, decode_pose

    stats = WatchStats()
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.MAXMSGSIZE, 1 << 20)
    sock.connect(address)
    echo(f"watching {address}")
    window_start, window_index = time.monotonic(), 0
    heard = time.monotonic()
    try:
        while stats.end is None and (count is None or stats.poses < count):
            now = time.monotonic()
            if now - window_start >= interval_s:
                echo(stats.line(window_index, now - window_start))
                window_start, window_index = now, len(stats.latencies)
            if timeout_s is not None and now - heard > timeout_s:
                echo(f"nothing from {address} for {timeout_s:g} s")
                break
            if not sock.poll(50):
                continue
            data = sock.recv()
            heard = time.monotonic()
            try:
                msg = decode_pose(data)
            except MessageError:
                stats.bad_messages += 1
                continue
            if msg["type"] == "end":
                stats.end = msg
                if on_message is not None:
                    on_message(msg)
                break
            try:
                latency = float(msg["latency_s"])
                incomplete = bool(msg.get("cameras_missing"))
                dropped = int(msg.get("groups_dropped", stats.groups_dropped))
                if on_message is not None:
                    on_message(msg)
            except (KeyError, TypeError, ValueError):  # MessageError is a ValueError
                stats.bad_messages += 1
                continue
            stats.latencies.append(latency)
            stats.incomplete += incomplete
            stats.groups_dropped = dropped
            stats.poses += 1
            stats.first_at = stats.first_at if stats.first_at is not None else heard
            stats.last_at = heard
    except KeyboardInterrupt:
        echo("interrupted")
    finally:
        sock.close(0)
    echo("total: " + stats.line())
    if stats.end is not None:
        echo(f"the session ended: {stats.end.get('frames_processed')} frames processed, "
             f"{stats.end.get('groups_dropped')} dropped, {stats.end.get('frames_never_received')} never received")
    return stats
