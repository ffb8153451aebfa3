"""A render worker: `phalanx worker --connect tcp://HOST:PORT --device cpu|cuda:N`.

``RenderWorker`` is the pure part (model, cameras, one in-process
``LocalEvaluator`` per camera: forward kinematics, projection, the Warp chamfer
kernel); ``WorkerServer`` is the socket shell around it.  The kernels treat
each (candidate, camera) on its own, so splitting the rig's cameras and
particles over workers changes no number.

A FRAME brings either silhouettes or, when CONFIGURE carried the skin
segmenter's decision tables, colour frames, which the worker segments with
the very function the coordinator uses (``common.segmentation.apply_table``)
before its distance transform.

A PING is answered between requests, so a worker busy in a kernel answers it
late, which is what the coordinator's per-iteration deadline measures; while
one message keeps the worker busy (an EVAL, a FRAME, a CONFIGURE whose kernels
compile) a second thread, which then holds the socket, sends a beat (a PONG of
seq 0) every heartbeat period, when the CONFIGURE asked for beats, so the
coordinator tells a busy worker from a hung one (docs/distributed.md,
"Failure handling").
"""
from __future__ import annotations

import os
import secrets
import socket
import sys
import threading
import time
import traceback
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import zmq

from common.netpoll import check_spin, poll, spin_left, worker_auto_spin
from common.trace import Trace
from common.protocol import (
    BEAT_SEQ,
    BEATS_CAPABILITY,
    PROTOCOL_VERSION,
    SEGMENTATION_CAPABILITY,
    Bye,
    Configure,
    Error,
    Eval,
    Frame,
    Ping,
    Pong,
    ProtocolError,
    Register,
    Result,
    VersionMismatch,
    decode,
    encode,
    printable_problem,
    shown,
)
from worker.evaluators import LocalEvaluator

EXIT_OK, EXIT_GONE, EXIT_REFUSED, EXIT_AUTH, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
# before CONFIGURE the worker does not know the rig; 1 GiB holds a colour FRAME
# of five 8192 x 8192 cameras (3 bytes a pixel)
WORKER_MAX_FRAME_BYTES = 1 << 30
SEND_TIMEOUT_MS = 2000
MIN_BEAT_S = 0.05  # beats of a busy worker at most this often, whatever the coordinator's heartbeat

_HANDSHAKE_FAILURES = {
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "the coordinator refused our CURVE key (not in its clients/ allow-list)",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "the security handshake failed (wrong server key, or one side "
                                         "uses CURVE and the other does not)",
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "the security handshake failed",
}


class StateError(RuntimeError):
    """A well-formed message that does not fit the worker's state (e.g. EVAL before CONFIGURE)."""


class RenderWorker:
    """The cameras of one CONFIGURE, behind in-process evaluators.

    An EVAL for all of the worker's cameras at one frame (the usual request)
    runs as one launch over (candidate, camera) of an evaluator holding every
    camera; a request for a subset (after a failover, or a camera split
    differently) runs on per-camera evaluators, made and given their frame
    when first needed.  The kernels treat every (candidate, camera) on its own,
    so both give the very numbers of in-process tracking.
    """

    def __init__(self, device: str = "cpu", threads: int | None = None, kernel: dict | None = None):
        self.device = device
        self.threads = threads
        # KernelConfig fields (``phalanx worker --kernel``), applied on top of the
        # device's default for the image size that CONFIGURE brings
        self.kernel = dict(kernel or {})
        self.config: Configure | None = None
        self._all: LocalEvaluator | None = None
        self._all_frame: int | None = None
        self._single: dict[int, LocalEvaluator] = {}
        self._single_frame: dict[int, int] = {}
        self._frame_of: dict[int, int] = {}
        self._sil_of: dict[int, np.ndarray] = {}

    def _evaluator(self, cameras: list) -> LocalEvaluator:
        cfg = self.config
        return LocalEvaluator(cfg.shape, cameras, cfg.chamfer, backend="warp", device=self.device,
                              threads=self.threads, kernel=self.kernel)

    def configure(self, cfg: Configure) -> None:
        self.close()
        self.config = cfg
        self._all = self._evaluator(list(cfg.cameras))

    @property
    def kernel_config(self):
        """The KernelConfig of the configured rig (None before CONFIGURE)."""
        return self._all.kernel_config if self._all is not None else None

    def _check_cameras(self, cams: tuple[int, ...]) -> None:
        if self.config is None:
            raise StateError("not configured yet (no CONFIGURE received)")
        foreign = sorted(set(cams) - set(self.config.camera_indices))
        if foreign:
            raise StateError(f"cameras {foreign} are not this worker's {list(self.config.camera_indices)}")

    def set_frame(self, msg: Frame) -> None:
        self._check_cameras(msg.camera_indices)
        w, h = self.config.image_size
        if msg.colour is not None:
            sils = self._segment(msg)
        else:
            sils = msg.silhouettes
            if sils.shape[1:] != (h, w):
                raise StateError(f"silhouettes: expected {h}x{w} images, got {sils.shape[1:]}")
        sils = np.asarray(sils, dtype=bool)
        for j, c in enumerate(msg.camera_indices):
            self._sil_of[c] = sils[j]
            self._frame_of[c] = msg.frame
            self._single_frame.pop(c, None)  # re-uploaded when a subset request needs it
        if tuple(msg.camera_indices) == tuple(self.config.camera_indices):
            # the camera distance transforms, computed here on the worker's device
            self._all.set_frame(msg.frame, sils)
            self._all_frame = msg.frame
        else:
            self._all_frame = None

    def _segment(self, msg: Frame) -> np.ndarray:
        """Silhouettes (C, H, W) of a colour FRAME, with the tables CONFIGURE brought."""
        seg = self.config.segmenter
        if seg is None:
            raise StateError("colour: this worker's CONFIGURE carried no segmenter, so it takes silhouettes "
                             "only (send CONFIGURE with segmenter tables first)")
        w, h = self.config.image_size
        if msg.colour.shape[1:] != (h, w, 3):
            raise StateError(f"colour: expected {h}x{w}x3 images, got {msg.colour.shape[1:]}")
        names = [self.config.camera_names[c] for c in msg.camera_indices]
        return np.stack([seg.predict(name, msg.colour[j]) for j, name in enumerate(names)])

    def _single_at(self, c: int, frame: int) -> LocalEvaluator:
        ev = self._single.get(c)
        if ev is None:
            ev = self._single[c] = self._evaluator([self.config.cameras[self.config.camera_indices.index(c)]])
        if self._single_frame.get(c) != frame:
            ev.set_frame(frame, self._sil_of[c][None])
            self._single_frame[c] = frame
        return ev

    def evaluate(self, msg: Eval) -> np.ndarray:
        self._check_cameras(msg.camera_indices)
        stale = [c for c in msg.camera_indices if self._frame_of.get(c) != msg.frame]
        if stale:
            raise StateError(f"EVAL for frame {msg.frame}, but cameras {stale} hold frame "
                             f"{[self._frame_of.get(c) for c in stale]}")
        own = tuple(self.config.camera_indices)
        if tuple(msg.camera_indices) == own:
            if self._all_frame != msg.frame:
                # the cameras' frames came in separate FRAMEs: one upload for all of them
                self._all.set_frame(msg.frame, np.stack([self._sil_of[c] for c in own]))
                self._all_frame = msg.frame
            out = self._all.evaluate(msg.poses)
        else:
            out = np.concatenate([self._single_at(c, msg.frame).evaluate(msg.poses) for c in msg.camera_indices])
        return np.ascontiguousarray(out, dtype=np.float32)

    def close(self) -> None:
        for ev in [self._all, *self._single.values()]:
            if ev is not None:
                ev.close()
        self._all, self._all_frame = None, None
        self._single, self._single_frame = {}, {}
        self._frame_of, self._sil_of = {}, {}


@dataclass
class WorkerOptions:
    connect: str
    device: str = "cpu"
    name: str | None = None
    auth_dir: str | None = None
    key_name: str = "worker"
    threads: int | None = None  # kernel threads on the CPU device; None: the evaluator's default
    coordinator_timeout_s: float = 60.0  # exit when nothing came from the coordinator this long
    register_interval_s: float = 2.0  # re-send REGISTER until CONFIGURE comes
    protocol_version: int = PROTOCOL_VERSION  # another value only to test refusals
    # after each message, poll without sleeping this long before blocking
    # (common.netpoll: the next EVAL of a tracking loop is due in a millisecond
    # or two); None: worker_auto_spin, 5 ms on CUDA, none on the CPU
    spin_s: float | None = None
    # KernelConfig fields of this worker's kernels (``--kernel NAME=VALUE``)
    kernel: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.name is not None:
            problem = printable_problem(self.name) if self.name else "it is empty"
            if problem is not None:
                raise ValueError(f"--name {self.name[:64]!r}: {problem} (a worker's name goes into log lines)")
        self.spin_s = worker_auto_spin(self.device) if self.spin_s is None else check_spin(self.spin_s, "spin_s")


def capabilities(device: str) -> dict:
    import warp as wp

    return {"warp": wp.__version__, "cuda_devices": int(wp.get_cuda_device_count()),
            "host": socket.gethostname(), "pid": os.getpid(), "instance": secrets.token_hex(8),
            "max_cameras": 64, "segmentation": SEGMENTATION_CAPABILITY, "beats": BEATS_CAPABILITY}


class Beats:
    """The beats of a busy worker: while the main thread is inside ``busy()`` it
    does not touch the socket, and this thread sends a PONG of seq 0 on it every
    ``period_s`` once the spell has lasted half a period.

    The lock is the socket's: the main thread holds it except inside ``busy()``,
    so the two threads never use the socket at once, and taking it over is the
    memory barrier ZeroMQ asks of a socket that changes threads."""

    def __init__(self, sock: zmq.Socket, encode_beat: Callable[[str], list], period_s: float = 0.2):
        self.sock = sock
        self.encode_beat = encode_beat
        self.period_s = period_s
        self.sent = 0
        self.lock = threading.Lock()
        self.lock.acquire()  # the main thread's
        self._spell: tuple[float, str] | None = None  # (monotonic start, session) while busy
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="worker-beats", daemon=True)
        self._thread.start()

    @contextmanager
    def busy(self, session: str):
        self._spell = (time.monotonic(), session)
        self.lock.release()
        try:
            yield
        finally:
            self.lock.acquire()
            self._spell = None

    def _run(self) -> None:
        last = -np.inf
        while not self._stop.wait(self.period_s / 2):
            spell = self._spell
            now = time.monotonic()
            if spell is None or now - spell[0] < self.period_s / 2 or now - last < self.period_s * 0.9:
                continue
            if not self.lock.acquire(blocking=False):
                continue
            try:
                if self._spell is spell:  # still the same spell: the main thread cannot end it without the lock
                    self.sock.send_multipart(self.encode_beat(spell[1]), copy=False, flags=zmq.NOBLOCK)
                    self.sent += 1
                    last = now
            except zmq.ZMQError:
                pass  # no connection, or the coordinator stopped reading: the beat is only news
            finally:
                self.lock.release()

    def close(self) -> None:
        """Stop the thread (the main thread holds the socket again)."""
        self._stop.set()
        self._thread.join()


class WorkerServer:
    """The DEALER-socket loop around a ``RenderWorker``; ``run()`` returns the exit status."""

    def __init__(self, options: WorkerOptions, log: Callable[[str], None] | None = None):
        self.opt = options
        self.name = options.name or f"{socket.gethostname()}-{os.getpid()}"
        self._log = log or (lambda m: print(m, file=sys.stderr, flush=True))
        self.worker = RenderWorker(options.device, options.threads, options.kernel)
        self.session = ""
        self.served = 0
        self.trace = Trace("worker")  # `phalanx worker --trace DIR` (common/trace.py: trace_to)
        self.beats: Beats | None = None
        self._beating = False  # the last CONFIGURE asked for beats

    def log(self, text: str) -> None:
        self._log(f"[worker {self.name}] {text}")

    def run(self) -> int:
        import warp as wp

        wp.init()  # quiet unless `phalanx -v` (common/warp_setup.py)
        wp.get_device(self.opt.device)  # an unknown device fails here, before registering
        caps = capabilities(self.opt.device)
        ctx = zmq.Context()
        sock = ctx.socket(zmq.DEALER)
        monitor = None
        try:
            # IMMEDIATE: never queue a REGISTER for a connection that is not up;
            # LINGER 0: a worker that leaves drops what it has not sent
            sock.setsockopt(zmq.IMMEDIATE, 1)
            sock.setsockopt(zmq.LINGER, 0)
            # every send gives up after this long (a coordinator gone mid-reply
            # must not hold the worker past its --timeout); the coordinator
            # sends an unanswered request again
            sock.setsockopt(zmq.SNDTIMEO, SEND_TIMEOUT_MS)
            sock.setsockopt(zmq.MAXMSGSIZE, WORKER_MAX_FRAME_BYTES)
            # no ROUTING_ID: the coordinator's socket gives every connection an id of
            # its own, which no other peer can take over (the name is a label)
            if self.opt.auth_dir:
                from common.curve import secure_client

                secure_client(sock, self.opt.auth_dir, self.opt.key_name)
            monitor = sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_FAILED_AUTH
                                              | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                                              | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL
                                              | zmq.EVENT_DISCONNECTED)
            sock.connect(self.opt.connect)
            self.log(f"connecting to {self.opt.connect} (device {self.opt.device}, protocol "
                     f"{self.opt.protocol_version}{', CURVE' if self.opt.auth_dir else ''}"
                     f"{f', spinning {self.opt.spin_s * 1e3:g} ms' if self.opt.spin_s else ''})")
            self.beats = Beats(sock, lambda session: encode(Pong(BEAT_SEQ), session, self.opt.protocol_version))
            return self._loop(sock, monitor, Register(self.name, self.opt.device, caps,
                                                      self.opt.protocol_version))
        except KeyboardInterrupt:
            self.log("interrupted")
            return EXIT_INTERRUPTED
        finally:
            if self.beats is not None:
                self.beats.close()
            self.worker.close()
            self.trace.close()
            if monitor is not None:
                sock.disable_monitor()
                monitor.close(0)
            sock.close(0)
            ctx.term()

    def _send(self, sock: zmq.Socket, msg, block: bool = True) -> bool:
        frames = encode(msg, self.session, self.opt.protocol_version)
        try:
            sock.send_multipart(frames, copy=False, flags=0 if block else zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False

    def _loop(self, sock: zmq.Socket, monitor: zmq.Socket, register: Register) -> int:
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        poller.register(monitor, zmq.POLLIN)
        last_heard = time.monotonic()
        last_register = -np.inf
        timeout = self.opt.coordinator_timeout_s
        spin = self.opt.spin_s
        last_active = -np.inf  # when the last message was handled
        while True:
            now = time.monotonic()
            if self.worker.config is None and now - last_register >= self.opt.register_interval_s:
                # with IMMEDIATE this fails until the connection is up; try again later
                if self._send(sock, register, block=False):
                    last_register = now
            # awake for the rest of the spin window after the last message, then asleep
            events = poll(poller, 0.1, spin_left(last_active, spin, now))
            for s, _ in events:
                if s is monitor:
                    from zmq.utils.monitor import recv_monitor_message

                    event = recv_monitor_message(monitor)
                    reason = _HANDSHAKE_FAILURES.get(event["event"])
                    if reason:
                        self.log(f"refused by {self.opt.connect}: {reason}; exiting")
                        return EXIT_AUTH
                    if event["event"] == zmq.EVENT_DISCONNECTED and self.worker.config is not None:
                        # the coordinator is gone; ZeroMQ reconnects to the address, and a
                        # coordinator started there again (--resume) gets a REGISTER
                        self.log(f"the coordinator at {self.opt.connect} went away; registering again "
                                 f"when one answers there (for up to {timeout:.0f} s)")
                        self.worker.config = None
                        self.session = ""
                        last_register = -np.inf
                    continue
                frames = sock.recv_multipart(copy=False)
                last_heard = time.monotonic()
                status = self._handle(sock, frames, time.perf_counter())
                if status is not None:
                    return status
                last_active = time.monotonic()
            # silent only when nothing is waiting: what came while this worker was busy
            # (a request whose kernels compile can take longer than the timeout) is queued
            if not events and time.monotonic() - last_heard > timeout:
                self.log(f"nothing from the coordinator for {timeout:.0f} s; exiting "
                         f"({self.served} requests served)")
                return EXIT_GONE

    def _handle(self, sock: zmq.Socket, frames: list, received_at: float) -> int | None:
        try:
            session, msg = decode(frames)
        except VersionMismatch as e:
            if e.op == "ERROR" and e.body.get("code") == "version" and self.worker.config is None:
                # the coordinator, answering our REGISTER, refuses this version
                self.log(f"refused by the coordinator: {e}; it says: {shown(e.body.get('reason', ''))}")
                return EXIT_REFUSED
            # anything else of another version is a message this worker cannot read:
            # say so and go on serving (a stray peer must not end it)
            self.log(f"ignored a {shown(e.op or 'message', 64)} it cannot read: {e}")
            if e.op not in ("ERROR", "BYE"):  # an ERROR for an ERROR could go back and forth for ever
                self._send(sock, Error("version", str(e), e.req))
            return None
        except ProtocolError as e:
            self.log(f"malformed message refused ({e.code}): {shown(e)}")
            self._send(sock, Error(e.code, str(e), e.req))
            return None
        if not isinstance(msg, Configure) and self.session and session != self.session \
                and not isinstance(msg, (Error, Bye)):
            self.log(f"{msg.wire_name} of session {session!r} refused: this worker's session is {self.session!r}")
            self._send(sock, Error("session", f"session {session!r} is not {self.session!r}",
                                   getattr(msg, "req", 0)))
            return None
        try:
            return self._dispatch(sock, msg, received_at)
        except StateError as e:
            self.log(f"{msg.wire_name} refused: {e}")
            self._send(sock, Error("state", f"{msg.wire_name}: {e}", getattr(msg, "req", 0)))
        except Exception as e:  # a bad request must never take the worker down
            self.log(f"{msg.wire_name} failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
            self._send(sock, Error("internal", f"{msg.wire_name}: {type(e).__name__}: {e}",
                                   getattr(msg, "req", 0)))
        return None

    def _busy(self, session: str | None = None):
        """While handling one message: beats, under ``session`` (default: this worker's)."""
        if self.beats is None or not self._beating:
            return nullcontext()
        return self.beats.busy(self.session if session is None else session)

    def _dispatch(self, sock: zmq.Socket, msg, received_at: float) -> int | None:
        """Act on one decoded message (``received_at``: its perf_counter, for the trace)."""
        if isinstance(msg, Ping):
            self._send(sock, Pong(msg.seq))
        elif isinstance(msg, Eval):
            t0 = time.perf_counter()
            self.trace.mark("w_recv", msg.req, received_at)
            self.trace.mark("w_eval_start", msg.req, t0)
            with self._busy():
                d = self.worker.evaluate(msg)
            self.served += 1
            t1 = time.perf_counter()
            self.trace.mark("w_eval_end", msg.req, t1)
            self._send(sock, Result(msg.req, msg.frame, msg.camera_indices, msg.offset, d, msg.attempt, t1 - t0))
        elif isinstance(msg, Frame):
            self.trace.mark("w_frame_recv", msg.frame, received_at)
            self.trace.mark("w_frame_start", msg.frame)
            with self._busy():
                self.worker.set_frame(msg)
            self.trace.mark("w_frame_end", msg.frame)
        elif isinstance(msg, Configure):
            self._beating = msg.beats
            if self.beats is not None:
                # beat as often as the coordinator PINGs, but not in a loop
                self.beats.period_s = max(msg.heartbeat_s, MIN_BEAT_S)
            with self._busy(msg.session):  # the first one loads, or compiles, the kernels
                self.worker.configure(msg)
            self.session = msg.session
            # a coordinator with slow heartbeats must not look gone
            self.opt.coordinator_timeout_s = max(self.opt.coordinator_timeout_s, 10 * msg.heartbeat_s)
            names = [msg.camera_names[c] for c in msg.camera_indices]
            k, n = msg.particle_slice
            seg = "segmenting colour frames here" if msg.segmenter is not None else "silhouettes only"
            kernel = ", ".join(f"{name}={value}" for name, value in self.worker.kernel_config.to_dict().items())
            self.log(f"session {msg.session}: cameras {names} ({msg.image_size[0]}x{msg.image_size[1]}), "
                     f"particle slice {k + 1} of {n}, {seg}; kernel {kernel}")
        elif isinstance(msg, Bye):
            self.log(f"coordinator said goodbye ({shown(msg.reason) or 'no reason'}); {self.served} requests served")
            return EXIT_OK
        elif isinstance(msg, Error):
            if msg.code == "not_registered":
                self.log(f"coordinator does not know this worker ({msg.reason}); registering again")
                self.worker.config = None
                self.session = ""
            elif msg.code in ("version", "refused"):
                self.log(f"coordinator refused this worker: {shown(msg.reason)}")
                return EXIT_REFUSED
            else:
                self.log(f"coordinator reported an error ({shown(msg.code, 64)}): {shown(msg.reason)}")
        else:
            raise StateError(f"a worker does not accept {msg.wire_name}")
        return None


def run_worker(options: WorkerOptions, log: Callable[[str], None] | None = None) -> int:
    return WorkerServer(options, log).run()

