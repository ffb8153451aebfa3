"""common.netpoll: a poll that spins before it sleeps, on real ZeroMQ sockets."""
from __future__ import annotations

import threading
import time

import pytest
import zmq

from common.netpoll import (AUTO_SPIN_S, check_spin, coordinator_auto_spin, parse_spin_ms, poll, usable_cores,
                            worker_auto_spin)


@pytest.fixture()
def pair():
    ctx = zmq.Context()
    a, b = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    a.bind("inproc://netpoll")
    b.connect("inproc://netpoll")
    poller = zmq.Poller()
    poller.register(b, zmq.POLLIN)
    yield a, b, poller
    a.close(0)
    b.close(0)
    ctx.term()


@pytest.mark.parametrize("spin_s", [0.0, 0.5])
def test_a_message_during_the_wait_is_returned(pair, spin_s) -> None:
    a, b, poller = pair
    sender = threading.Timer(0.02, lambda: a.send(b"x"))
    sender.start()
    t0 = time.perf_counter()
    events = poll(poller, 5.0, spin_s)
    sender.join()
    assert events == [(b, zmq.POLLIN)] and b.recv() == b"x"
    # not the timeout, nor (while spinning) the end of the spin window
    assert time.perf_counter() - t0 < (0.4 if spin_s else 4.0)


def test_the_spin_stays_awake_and_the_block_sleeps(pair) -> None:
    _, _, poller = pair
    t0 = time.thread_time()
    poll(poller, 0.1, 0.1)
    spinning = time.thread_time() - t0
    t0 = time.thread_time()
    poll(poller, 0.1, 0.0)
    blocking = time.thread_time() - t0
    # CPU seconds of this thread: about the window while spinning, next to none asleep
    assert spinning > 0.03 and blocking < 0.02


@pytest.mark.parametrize("spin_s,timeout_s", [(0.0, 0.05), (0.02, 0.05), (0.2, 0.05), (0.05, 0.0)])
def test_nothing_comes_back_after_the_timeout(pair, spin_s, timeout_s) -> None:
    _, _, poller = pair
    t0 = time.perf_counter()
    assert poll(poller, timeout_s, spin_s) == []
    elapsed = time.perf_counter() - t0
    # it waits the timeout (a spin longer than it does not stretch it)
    assert timeout_s * 0.9 <= elapsed < timeout_s + 1.0


def test_a_queued_message_is_seen_at_once_with_no_timeout(pair) -> None:
    a, b, poller = pair
    a.send(b"y")
    time.sleep(0.01)
    assert poll(poller, 0.0, 0.1) == [(b, zmq.POLLIN)]


def test_spin_must_be_seconds_in_range() -> None:
    assert check_spin(0.002) == 0.002
    for bad in (-0.001, float("nan"), float("inf"), 2.0):
        with pytest.raises(ValueError, match="spin_s"):
            check_spin(bad)


def test_spin_ms_and_auto() -> None:
    assert parse_spin_ms("auto") is None and parse_spin_ms(" AUTO ") is None
    assert parse_spin_ms("5") == 0.005 and parse_spin_ms(0) == 0.0
    for bad in ("fast", "-1", "5000", "nan"):
        with pytest.raises(ValueError, match="--spin-ms"):
            parse_spin_ms(bad)
    # a worker spins on CUDA only: on the CPU its kernels need every core
    assert worker_auto_spin("cuda:1") == AUTO_SPIN_S and worker_auto_spin("cpu") == 0.0
    # a coordinator spins when every worker is CUDA and cores are left for it
    assert coordinator_auto_spin(["cuda:0", "cuda:1"], local_workers=2, cores=16) == AUTO_SPIN_S
    assert coordinator_auto_spin(["cuda:0", "cpu"], local_workers=0, cores=16) == 0.0
    assert coordinator_auto_spin(["cuda:0"] * 4, local_workers=4, cores=5) == 0.0
    assert coordinator_auto_spin(["cuda:0"] * 4, local_workers=0, cores=2) == AUTO_SPIN_S
    assert coordinator_auto_spin([], local_workers=0, cores=16) == 0.0


def test_worker_options_default_to_auto() -> None:
    from worker.server import WorkerOptions

    assert WorkerOptions("tcp://127.0.0.1:1", "cpu").spin_s == 0.0
    assert WorkerOptions("tcp://127.0.0.1:1", "cuda:0").spin_s == AUTO_SPIN_S
    assert WorkerOptions("tcp://127.0.0.1:1", "cuda:0", spin_s=0.0).spin_s == 0.0
    with pytest.raises(ValueError, match="spin_s"):
        WorkerOptions("tcp://127.0.0.1:1", "cpu", spin_s=-1.0)


def test_usable_cores_is_this_process_share() -> None:
    import os

    n = usable_cores()
    assert 1 <= n <= (os.cpu_count() or n)


def test_spin_left_is_what_remains_of_the_window() -> None:
    from common.netpoll import spin_left

    assert spin_left(10.0, 0.005, 10.002) == pytest.approx(0.003)
    assert spin_left(10.0, 0.005, 10.01) == 0.0 and spin_left(10.0, 0.0, 10.0) == 0.0
