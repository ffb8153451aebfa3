"""What the service tests share: a collecting log, fast remote settings, a small tracking setup."""
from __future__ import annotations

import signal
import socket
import subprocess

import zmq

from common.protocol import Register, decode
from coordinator.service.launch import worker_command
from coordinator.service.remote import RemoteSettings

# a small, quick tracker whose runs through workers must equal the in-process one; the
# filter alone (refine 0), so that a frame is `repeat` requests and one for its estimate
# (test_distributed.py tracks with the local search through workers too)
TRACK = dict(model="constrained", particles=24, repeat=2, init="truth", seed=3, refine=0)
FAST = RemoteSettings(heartbeat_s=0.2, heartbeat_timeout_s=5.0, deadline_s=20.0, wait_workers_s=60.0)


def sigint_default() -> None:
    """``preexec_fn`` for a child that Ctrl-C must reach: SIGINT at its default, as a shell
    gives it.  A pytest-xdist worker (or a background job of a non-interactive shell) may
    ignore SIGINT, and a child that starts with it ignored never turns it into
    KeyboardInterrupt (a replay sent its SIGINT played on to its last frame and exited 0)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Log(list):
    """A ``log`` callable that keeps its lines."""

    def __call__(self, line: str) -> None:
        self.append(line)

    def has(self, *parts: str) -> bool:
        return any(all(p in line for p in parts) for line in self)


class RawWorker:
    """A real worker process facing a bare ROUTER socket, so that a test speaks the
    protocol itself (garbage, refusals, odd payloads) and reads the worker's log."""

    session = "feedfacecafebeef"

    def __init__(self, timeout_s: float = 30, threads: int | None = None) -> None:
        self.ctx = zmq.Context()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        port = self.router.bind_to_random_port("tcp://127.0.0.1")
        self.proc = subprocess.Popen(worker_command(f"tcp://127.0.0.1:{port}", "cpu", "w0", timeout_s=timeout_s,
                                                    threads=threads), stderr=subprocess.PIPE, text=True)
        self.ident = b""
        self.log = ""

    def register(self) -> Register:
        """The worker's first REGISTER (it repeats it until CONFIGURE comes)."""
        assert self.router.poll(60000)
        ident, *frames = self.router.recv_multipart(copy=False)
        self.ident = ident.bytes
        return decode(frames)[1]

    def send(self, *frames) -> None:
        self.router.send_multipart([self.ident, *frames], copy=False)

    def recv(self, timeout_ms: int = 30000):
        while True:
            assert self.router.poll(timeout_ms), "the worker did not answer"
            msg = decode(self.router.recv_multipart(copy=False)[1:])[1]
            if not isinstance(msg, Register):
                return msg

    def __enter__(self) -> "RawWorker":
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.router.close(0)
        self.ctx.term()
        self.log = self.proc.stderr.read()


# a peer that floods a coordinator with PINGs as fast as its socket takes them
# (blocking while it has no connection), saying "flooding" once it has begun
FLOODER = """
import sys
import zmq
from common.protocol import Ping, encode
sock = zmq.Context().socket(zmq.DEALER)
sock.setsockopt(zmq.LINGER, 0)
sock.connect(sys.argv[1])
ping = encode(Ping(1), "")
sock.send_multipart(ping, copy=False)
print("flooding", flush=True)
while True:
    sock.send_multipart(ping, copy=False)
"""


def start_flooder(endpoint: str) -> subprocess.Popen:
    """A real flooding process (FLOODER) at ``endpoint``, once it floods."""
    import sys

    proc = subprocess.Popen([sys.executable, "-c", FLOODER, endpoint], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "flooding", "the flooder did not start"
    return proc


def free_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
