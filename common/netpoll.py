"""Waiting for ZeroMQ traffic, optionally spinning first.

A thread that blocks in ``poll`` is put to sleep, and waking it when a message
arrives costs the scheduler's wake-up: microseconds on an idle bare-metal core,
but on a virtual machine whose idle CPUs halt it can be a large part of a
millisecond, several times per round trip (ZeroMQ's I/O threads and the
application threads on both sides).  ``poll`` with ``spin_s > 0`` first polls
without blocking for up to ``spin_s`` seconds, so a reply that comes within
that window is picked up by a thread that never slept; then it blocks for the
rest of the timeout.  Spinning burns one CPU while it lasts: worth it for a
worker or coordinator whose next message is due in a millisecond or two and
that has a core of its own, not on a machine whose cores run CPU kernels.
"""
from __future__ import annotations

import math
import os
import time

import zmq

__all__ = ["AUTO_SPIN_S", "check_spin", "coordinator_auto_spin", "parse_spin_ms", "poll", "spin_left", "usable_cores",
           "worker_auto_spin"]

# the spin window "auto" picks where it spins: an iteration's next message is
# due within a millisecond or two (docs/benchmarks.md: 5 ms took one local CUDA
# worker at 128 px from 27.5 to 32 frames/s on an H100 host)
AUTO_SPIN_S = 0.005


def check_spin(spin_s: float, what: str = "spin_s") -> float:
    s = float(spin_s)
    if not math.isfinite(s) or s < 0 or s > 1.0:
        raise ValueError(f"{what}: expected seconds in [0, 1], got {spin_s!r}")
    return s


def parse_spin_ms(text: str | float, what: str = "--spin-ms") -> float | None:
    """A ``--spin-ms`` value: "auto" -> None (decided by the process), else seconds."""
    if isinstance(text, str) and text.strip().lower() == "auto":
        return None
    try:
        ms = float(text)
    except (TypeError, ValueError):
        ms = math.nan
    if not 0.0 <= ms <= 1000.0:
        raise ValueError(f"{what}: expected milliseconds in [0, 1000] or 'auto', got {text!r}")
    return ms / 1e3


def worker_auto_spin(device: str) -> float:
    """A worker's "auto": spin on a CUDA device (its CPU only waits for the GPU),
    not on the CPU device (a spinning core is one its kernels lose)."""
    return AUTO_SPIN_S if str(device).startswith("cuda") else 0.0


def usable_cores() -> int:
    """The CPUs this process may run on (its affinity: a container's or a job's
    share, not the whole host's), else the host's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def coordinator_auto_spin(worker_devices: list[str], local_workers: int, cores: int | None) -> float:
    """A coordinator's "auto": spin when every worker renders on CUDA and this
    machine keeps a core for itself beside each local worker's spinning one."""
    if not worker_devices or not all(str(d).startswith("cuda") for d in worker_devices):
        return 0.0
    return AUTO_SPIN_S if (cores or 1) >= local_workers + 2 else 0.0


def spin_left(last_active: float, spin_s: float, now: float) -> float:
    """What is left of a spin window of ``spin_s`` opened at ``last_active`` (the
    last message handled), at ``now``: a server spins only while its next request
    is due soon."""
    return max(0.0, last_active + spin_s - now) if spin_s else 0.0


def poll(poller: zmq.Poller, timeout_s: float, spin_s: float = 0.0) -> list:
    """``poller.poll`` for up to ``timeout_s`` seconds, the first ``spin_s`` of them without sleeping."""
    timeout_s = max(0.0, float(timeout_s))
    if spin_s > 0.0 and timeout_s > 0.0:
        start = time.perf_counter()
        end = start + min(spin_s, timeout_s)
        while True:
            events = poller.poll(0)
            if events:
                return events
            now = time.perf_counter()
            if now >= end:
                break
        timeout_s -= now - start
        if timeout_s <= 0.0:
            return []
    return poller.poll(int(math.ceil(timeout_s * 1000.0)))
