"""`phalanx bench --transport`: the round trip of one EVAL and its RESULT.

A child process stands in for a render worker: it decodes each EVAL with the
real protocol and answers a RESULT of zeros, at once or after keeping its CPU
busy for ``work_ms`` (as a CUDA worker does while it waits for its kernel,
and while the coordinator sleeps in ``poll``: long enough for idle CPUs to
go to sleep); the rows give the round trip less that work, so what is timed
is the transport alone (encode, ZeroMQ, the wake-ups of both processes,
decode), for TCP on the loopback and IPC, with both sides blocking in
``poll`` or spinning first (``common.netpoll``).  The in-process encode +
decode of the same two messages is timed too, and so is the floor: the same
bytes sent and answered through the same sockets, both sides blocking in
``recv``, with no codec and no poller (``raw`` rows), the stand-in busy for
the same times before it answers (a process that slept through the work
wakes slower than one that did not), so that what phalanx adds reads off
beside what ZeroMQ and the scheduler cost on the machine.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass

import numpy as np
import zmq

from common.netpoll import poll, spin_left
from common.pose import NUM_DOF
from common.protocol import Bye, Eval, Pong, Result, decode, encode

SESSION = "bench"


@dataclass
class TransportResult:
    transport: str
    spin_ms: float
    work_ms: float
    poses: int
    cameras: int
    round_trips: int
    median_us: float
    p10_us: float
    p90_us: float
    bytes_out: int = 0  # an EVAL's frames, and its RESULT's
    bytes_back: int = 0
    raw: bool = False  # the floor: the same bytes, no codec, no poller

    def to_dict(self) -> dict:
        return asdict(self)


def _result_frames(poses: int, cameras: int) -> list:
    """A RESULT of zeros for ``poses`` poses and ``cameras`` cameras, encoded."""
    return encode(Result(1, 0, tuple(range(cameras)), 0, np.zeros((cameras, poses), dtype=np.float32)), SESSION)


def _busy(seconds: float) -> None:
    """Keep this CPU busy for ``seconds``: a worker that waits on its kernel."""
    until = time.perf_counter() + seconds
    while time.perf_counter() < until:
        pass


def serve_raw(endpoint: str, poses: int, cameras: int, work_s: float = 0.0) -> int:
    """The floor's stand-in: answer every message of two or more frames with a
    RESULT's frames encoded once, after ``work_s`` of busy CPU, blocking in
    ``recv``; a one-frame message ends it."""
    ctx = zmq.Context()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    reply = _result_frames(poses, cameras)
    try:
        sock.send(b"ready")
        while len(sock.recv_multipart(copy=False)) > 1:
            if work_s:
                _busy(work_s)
            sock.send_multipart(reply, copy=False)
        return 0
    finally:
        sock.close(0)
        ctx.term()


def serve(endpoint: str, spin_s: float, work_s: float = 0.0) -> int:
    """The stand-in worker: answer every EVAL with zeros, after ``work_s`` of busy
    CPU, until a BYE."""
    ctx = zmq.Context()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    poller = zmq.Poller()
    poller.register(sock, zmq.POLLIN)
    sock.send_multipart(encode(Pong(0), SESSION), copy=False)
    last = time.perf_counter()
    try:
        while True:
            # spin only while the next EVAL is due soon: right after the last one
            if not poll(poller, 10.0, spin_left(last, spin_s, time.perf_counter())):
                return 1  # the bench went away
            _, msg = decode(sock.recv_multipart(copy=False))
            if isinstance(msg, Bye):
                return 0
            if isinstance(msg, Eval):
                _busy(work_s)
                d = np.zeros((len(msg.camera_indices), msg.poses.shape[0]), dtype=np.float32)
                sock.send_multipart(encode(Result(msg.req, msg.frame, msg.camera_indices, msg.offset, d,
                                                  msg.attempt), SESSION), copy=False)
                last = time.perf_counter()
    finally:
        sock.close(0)
        ctx.term()


def _codec_us(poses: np.ndarray, cameras: int, repeats: int) -> float:
    """In-process encode + decode of one EVAL and one RESULT, microseconds."""
    cams = tuple(range(cameras))
    d = np.zeros((cameras, poses.shape[0]), dtype=np.float32)
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        # every frame as the buffer a zero-copy receive hands over (recv_multipart(copy=False)
        # gives zmq.Frame buffers); the socket's own copies are in the round-trip rows
        _, m = decode([memoryview(f) for f in encode(Eval(i + 1, 0, cams, 0, poses), SESSION)])
        decode([memoryview(f) for f in encode(Result(m.req, 0, cams, 0, d), SESSION)])
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


@contextmanager
def _stand_in(transport: str, *args: str):
    """(ROUTER socket, its poller, the stand-in's routing id): a child process
    ``python -m coordinator.bench.transport ENDPOINT *args`` connected to a fresh
    socket over ``transport``; the child is reaped (or killed) on the way out."""
    with tempfile.TemporaryDirectory(prefix="phalanx-transport-") as tmp:
        ctx = zmq.Context()
        sock = ctx.socket(zmq.ROUTER)
        sock.setsockopt(zmq.LINGER, 0)
        if transport == "tcp":
            sock.bind("tcp://127.0.0.1:*")
        elif transport == "ipc":
            sock.bind(f"ipc://{os.path.join(tmp, 'bench.sock')}")
        else:
            raise ValueError(f"transport: expected tcp or ipc, got {transport!r}")
        endpoint = sock.getsockopt(zmq.LAST_ENDPOINT).decode()
        child = subprocess.Popen([sys.executable, "-m", "coordinator.bench.transport", endpoint, *args])
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        try:
            if not poll(poller, 60.0):
                raise RuntimeError(f"the stand-in worker did not connect to {endpoint} within 60 s")
            yield sock, poller, sock.recv_multipart()[0]
            child.wait(10)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait()
            sock.close(0)
            ctx.term()


def _result(transport: str, spin_s: float, work_s: float, poses: np.ndarray, cameras: int,
            times: list[float], raw: bool = False) -> TransportResult:
    us = np.asarray(times) * 1e6
    return TransportResult(transport, spin_s * 1e3, work_s * 1e3, poses.shape[0], cameras, len(times),
                           float(np.median(us)), float(np.percentile(us, 10)), float(np.percentile(us, 90)),
                           _nbytes(encode(Eval(1, 0, tuple(range(cameras)), 0, poses), SESSION)),
                           _nbytes(_result_frames(poses.shape[0], cameras)), raw)


def _nbytes(frames: list) -> int:
    """The bytes of a message's frames."""
    return sum(memoryview(f).nbytes for f in frames)


def round_trips(transport: str, spin_s: float, poses: np.ndarray, cameras: int, repeats: int,
                work_s: float = 0.0, warmup: int = 50) -> TransportResult:
    """``repeats`` timed EVAL -> RESULT round trips to a fresh stand-in worker
    that works ``work_s`` on each; the times are less that work."""
    cams = tuple(range(cameras))
    times = []
    with _stand_in(transport, str(spin_s), str(work_s)) as (sock, poller, ident):
        for i in range(warmup + repeats):
            t0 = time.perf_counter()
            sock.send_multipart([ident, *encode(Eval(i + 1, 0, cams, 0, poses), SESSION)], copy=False)
            if not poll(poller, 10.0, spin_s):
                raise RuntimeError(f"no RESULT from the stand-in worker within 10 s ({transport})")
            frames = sock.recv_multipart(copy=False)
            _, res = decode(frames[1:])
            if not isinstance(res, Result) or res.req != i + 1:
                raise RuntimeError(f"unexpected reply {res!r}")
            if i >= warmup:
                times.append(time.perf_counter() - t0 - work_s)
        sock.send_multipart([ident, *encode(Bye("bench over"), SESSION)])
    return _result(transport, spin_s, work_s, poses, cameras, times)


def raw_round_trips(transport: str, poses: np.ndarray, cameras: int, repeats: int,
                    work_s: float = 0.0, warmup: int = 50) -> TransportResult:
    """The floor: ``repeats`` round trips of an EVAL's frames (encoded once) and a
    RESULT's, through the same sockets as ``round_trips``, the stand-in busy
    ``work_s`` on each, both sides blocking in ``recv``, nothing encoded,
    decoded or polled; the times are less that work."""
    out = encode(Eval(1, 0, tuple(range(cameras)), 0, poses), SESSION)
    times = []
    with _stand_in(transport, "raw", str(poses.shape[0]), str(cameras), str(work_s)) as (sock, _, ident):
        for i in range(warmup + repeats):
            t0 = time.perf_counter()
            sock.send_multipart([ident, *out], copy=False)
            sock.recv_multipart(copy=False)
            if i >= warmup:
                times.append(time.perf_counter() - t0 - work_s)
        sock.send_multipart([ident, b"bye"])
    return _result(transport, 0.0, work_s, poses, cameras, times, raw=True)


def run_transport(poses: int = 1024, cameras: int = 5, repeats: int = 500, spin_ms: float = 5.0,
                  work_ms: tuple[float, ...] = (0.0, 1.5), log=print) -> dict:
    rng = np.random.default_rng(0)
    p = rng.uniform(-30, 30, (poses, NUM_DOF)).astype(np.float32)
    out = {"codec_us": _codec_us(p, cameras, 200), "round_trips": []}
    log(f"encode + decode of an EVAL of {poses} poses and its RESULT for {cameras} cameras, in process: "
        f"{out['codec_us']:.0f} us")
    for work in work_ms:
        for transport in ("tcp", "ipc"):
            for spin in (0.0, spin_ms / 1e3):
                r = round_trips(transport, spin, p, cameras, repeats, work / 1e3)
                out["round_trips"].append(r.to_dict())
                how = f"spinning {spin * 1e3:g} ms" if spin else "blocking"
                log(f"  worker busy {work:g} ms  {transport:<4} {how:<16} round trip less the work: median "
                    f"{r.median_us:7.0f} us (10%: {r.p10_us:.0f}, 90%: {r.p90_us:.0f}; {repeats} trips)")
    for work in work_ms:
        for transport in ("tcp", "ipc"):
            r = raw_round_trips(transport, p, cameras, repeats, work / 1e3)
            out["round_trips"].append(r.to_dict())
            log(f"  floor, busy {work:g} ms: ZeroMQ alone  {transport:<4} blocking, the same {r.bytes_out:,} + "
                f"{r.bytes_back:,} bytes: median {r.median_us:7.0f} us (10%: {r.p10_us:.0f}, 90%: {r.p90_us:.0f}; "
                f"{repeats} trips)")
    return out


if __name__ == "__main__":
    if sys.argv[2] == "raw":
        sys.exit(serve_raw(sys.argv[1], int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])))
    sys.exit(serve(sys.argv[1], float(sys.argv[2]), float(sys.argv[3])))
