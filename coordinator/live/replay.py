"""``phalanx replay``: a sequence directory played as a live ZeroMQ source (docs/live.md).

Frames go out in real time at ``fps``, one camera-frame message per camera
and frame, on an XPUB socket (a PUB that also sees its subscribers, so that
the clock can start once the first one is there); ``drop`` leaves out that
share of camera-frames at random.  At the end every camera's end message
says how many of its camera-frames were sent and dropped.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from coordinator.live.messages import encode_end, encode_frame
from coordinator.live.session import bind_publisher, drain_subscriptions, wait_for_subscribers
from coordinator.live.sources import SequenceSource


@dataclass
class ReplaySummary:
    frames: int
    cameras: int
    sent: int
    dropped: int
    skipped: int
    seconds: float
    address: str
    interrupted: bool = False

    def line(self) -> str:
        total = self.sent + self.dropped
        share = 100.0 * self.dropped / total if total else 0.0
        skipped = f", skipped {self.skipped} whose time had passed" if self.skipped else ""
        return (f"replay: sent {self.sent} camera-frames, dropped {self.dropped} ({share:.1f}%){skipped} of "
                f"{self.frames} frames x {self.cameras} cameras in {self.seconds:.1f} s to {self.address}"
                f"{'; interrupted' if self.interrupted else ''}")


def run_replay(seq_dir: str | Path, publish: str, fps: float | None = None, drop: float = 0.0, seed: int = 0,
               cameras: list[str] | None = None, start_at: float | None = None,
               wait_subscriber_s: float = 30.0, log: Callable[[str], None] = print) -> ReplaySummary:
    """Play ``seq_dir`` on ``publish`` (bound); see the module docstring.  ``start_at``:
    when the sequence's first frame is due (epoch seconds), shared by several
    replays of one take; ``wait_subscriber_s`` 0: start at once."""
    import zmq

    src = SequenceSource(seq_dir, cameras, fps, drop, seed, start_at=start_at)
    try:
        sock = bind_publisher(publish, queue=100000)
    except ValueError:
        src.close()
        raise
    address = sock.getsockopt_string(zmq.LAST_ENDPOINT)
    interrupted = False
    t0 = time.perf_counter()
    try:
        if wait_subscriber_s:
            log(f"[replay] {address}: waiting for a subscriber")
            wait_for_subscribers(sock, 1, wait_subscriber_s, address)
        t0 = time.perf_counter()
        src.start()
        while True:
            cf = src.read(0.2)
            if cf is not None:
                sock.send_multipart(encode_frame(cf), copy=False)
                drain_subscriptions(sock)
            elif src.finished:
                break
        for c in src.cameras:
            sock.send_multipart(encode_end(c, src.sent[c], src.dropped[c]))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        sock.close()
        src.close()
    stats = src.stats()
    return ReplaySummary(len(src.frames), len(src.cameras), stats["sent"], stats["dropped"], stats["skipped"],
                         time.perf_counter() - t0, address, interrupted)
