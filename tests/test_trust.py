"""Trust only what is authenticated: binding without keys, impostors of every kind,
bad results, and the coordinator's bound on waiting; real ZeroMQ sockets on
127.0.0.1 and real worker processes (Warp CPU)."""
from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zmq
import zmq.auth
from click.testing import CliRunner

from common.camera import load_calibration
from common.curve import make_keys, secure_client
from common.errors import ServiceError
from common.hand import HandShape
from common.protocol import (
    PROTOCOL_VERSION,
    Bye,
    Configure,
    Error,
    Eval,
    Frame,
    Ping,
    Pong,
    Register,
    Result,
    decode,
    decode_header,
    encode,
)
from common.render import ChamferSettings
from common.sequence import Sequence
from common.tracks import load_tracks
from coordinator.cli import main as cli
from coordinator.service.launch import LocalWorkers, worker_command
from coordinator.service.remote import RemoteEvaluator, RemoteSettings, is_loopback
from coordinator.synthesis.synth import SynthSettings, synthesize
from coordinator.track import TrackSettings, run_track
from worker.evaluators import LocalEvaluator
from service_helpers import FAST, TRACK, Log, RawWorker

pytestmark = pytest.mark.timeout(150)
ROOT = Path(__file__).resolve().parents[1]
TRACK_ARGS = [a for k, v in TRACK.items() for a in (f"--{k.replace('_', '-')}", str(v))]
FRAMES = 4


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("trust") / "seq"
    synthesize(out, SynthSettings(transitions=6, frames_per_transition=4, num_cameras=2, image_size=48, seed=11),
               progress=False)
    return out


def _rig(seq: Path):
    with Sequence.open(seq) as sq:
        return HandShape.load(seq / "hand.toml"), load_calibration(sq.calibration_path)


@pytest.fixture(scope="module")
def local(seq, tmp_path_factory):
    """In-process tracking: what every run with an impostor must still give."""
    out = tmp_path_factory.mktemp("local") / "tracks.npz"
    shape, cams = _rig(seq)
    run_track(seq, out, TrackSettings(max_frames=FRAMES, **TRACK), evaluator=LocalEvaluator(shape, cams, threads=1),
              progress=False, log=lambda m: None)
    return load_tracks(out)


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    """Two allowed client keys: the real workers' and another one."""
    d = tmp_path_factory.mktemp("keys")
    make_keys(d)
    make_keys(d, "intruder")
    return d


def _same_tracks(a, b) -> None:
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_allclose(a.poses, b.poses, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.chamfer, b.chamfer, rtol=1e-6)
    np.testing.assert_array_equal(a.cameras_used, b.cameras_used)
    assert a.complete and b.complete


class Hooked(RemoteEvaluator):
    """A real RemoteEvaluator that runs ``hooks[frame](self)`` just before that frame starts."""

    hooks: dict = {}

    def set_frame(self, frame, silhouettes):
        hook = self.hooks.pop(frame, None)
        if hook is not None:
            hook(self)
        super().set_frame(frame, silhouettes)


@contextmanager
def _service(seq: Path, workers: int = 2, auth_dir: Path | None = None, cls=Hooked,
             settings: RemoteSettings = FAST, timeout_s: float | None = None):
    """A coordinator (``cls``) with ``workers`` real worker processes (``timeout_s``:
    their --timeout), once they have registered: (the coordinator, its log)."""
    shape, cams = _rig(seq)
    log = Log()
    with cls("tcp://127.0.0.1:*", shape, cams, ChamferSettings(), settings, auth_dir=auth_dir, log=log) as ev:
        with LocalWorkers(workers, ev.endpoint, "cpu", auth_dir=auth_dir and str(auth_dir), log=log,
                          grace_s=3, timeout_s=timeout_s) as lw:
            ev.local_workers = lw
            try:
                ev.wait_for_workers(workers)
                yield ev, log
            finally:
                ev.say_goodbye()


def _track(ev, log: Log, seq: Path, out: Path, hooks: dict):
    """Track FRAMES frames through ``ev``, running ``hooks``: (the log lines of this run, its tracks)."""
    ev.hooks = dict(hooks)
    start = len(log)
    run_track(seq, out, TrackSettings(max_frames=FRAMES, **TRACK), evaluator=ev, progress=False, log=log)
    assert not ev.hooks, "a hook never ran"
    return Log(log[start:]), load_tracks(out)


def _run(seq: Path, out: Path, hooks: dict, **service):
    """Track FRAMES frames with a coordinator and real worker processes of its own (``_service``),
    running ``hooks``: (its whole log, the tracks)."""
    with _service(seq, **service) as (ev, log):
        _, tracks = _track(ev, log, seq, out, hooks)
    return log, tracks


def _shared_service(seq: Path, **kw):
    """``_service`` for the cases of one test, which leave its workers as they found them:
    the workers wait out the other tests of the module that run between those cases
    (--timeout 600), as the coordinator does not talk to them meanwhile."""
    return _service(seq, timeout_s=600, **kw)


def _pump(ev: RemoteEvaluator, seconds: float, until=lambda: False) -> None:
    """Serve the coordinator's socket for ``seconds`` (or until ``until()``)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end and not until():
        ev._pump(0.02)


class Peer:
    """An impostor: a bare DEALER that speaks the protocol itself."""

    def __init__(self, ctx: zmq.Context, endpoint: str, keys: Path | None = None, key_name: str = "worker",
                 routing_id: bytes | None = None):
        self.sock = ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if routing_id is not None:
            self.sock.setsockopt(zmq.ROUTING_ID, routing_id)
        if keys is not None:
            secure_client(self.sock, keys, key_name)
        self.monitor = self.sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_SUCCEEDED)
        self.sock.connect(endpoint)
        self.session = ""

    def register(self, name: str = "impostor", device: str = "cpu", **caps) -> None:
        caps = {"instance": secrets.token_hex(8), "host": "impostor", **caps}
        self.send(Register(name, device, caps))

    def send(self, msg, version: int = PROTOCOL_VERSION) -> None:
        self.sock.send_multipart(encode(msg, self.session, version), copy=False)

    def recv(self, timeout_ms: int = 0):
        if not self.sock.poll(timeout_ms):
            return None
        return decode(self.sock.recv_multipart(copy=False))[1]

    def handshake_done(self) -> bool:
        return bool(self.monitor.poll(0))

    def close(self) -> None:
        self.sock.disable_monitor()
        self.monitor.close(0)
        self.sock.close(0)


class ScriptedWorker(threading.Thread):
    """An impostor that registers and then keeps answering, in a thread of its own:
    PING gets PONG, and every message also goes to ``answer(msg)``, whose
    messages it sends back; ``forge`` (set from outside) is sent as soon as set.
    A BYE ends it (its connection closes), as it ends a worker, so that a
    coordinator saying goodbye does not wait out its bound for this one."""

    def __init__(self, endpoint: str, answer, name: str = "impostor"):
        super().__init__(daemon=True)
        self.endpoint, self.answer, self.name = endpoint, answer, name
        self.ctx = zmq.Context()
        self.stop = threading.Event()
        self.received: list = []
        self.forge: list = []  # messages to send now (list.pop is atomic)
        self.error: BaseException | None = None

    def run(self) -> None:
        peer = Peer(self.ctx, self.endpoint)
        try:
            peer.register(self.name)
            while not self.stop.is_set():
                while self.forge:
                    peer.send(self.forge.pop(0))
                msg = peer.recv(10)
                if msg is None:
                    continue
                self.received.append(msg)
                if isinstance(msg, Bye):
                    break
                if isinstance(msg, Configure):
                    peer.session = msg.session
                if isinstance(msg, Ping):
                    peer.send(Pong(msg.seq))
                for out in self.answer(msg):
                    peer.send(out)
        except BaseException as e:  # noqa: BLE001  (reported by close)
            self.error = e
        finally:
            peer.close()

    def close(self) -> None:
        self.stop.set()
        self.join(10)
        self.ctx.term()
        if self.error is not None:
            raise self.error


def _worker_of(ev, name: str):
    return next(w for w in ev.workers if w.name == name)


def _join(ev, peer: ScriptedWorker) -> None:
    """Start ``peer`` and serve the coordinator until it has registered and has its cameras."""
    before = len(ev.workers)
    peer.start()
    _pump(ev, 20, lambda: any(isinstance(m, Configure) for m in peer.received))
    assert len(ev.workers) == before + 1 and _worker_of(ev, peer.name).cameras, ev.workers


# --- 1. no unauthenticated workers on an address others can reach -------------------


@pytest.mark.parametrize("endpoint, local", [
    ("tcp://127.0.0.1:*", True), ("tcp://127.0.0.1:0", True), ("tcp://127.3.4.5:5555", True),
    ("tcp://localhost:5555", True), ("tcp://[::1]:5555", True), ("ipc:///tmp/phalanx.sock", True),
    ("inproc://workers", True), ("ws://127.0.0.1:5555/phalanx", True),
    ("tcp://*:5555", False), ("tcp://0.0.0.0:5555", False), ("tcp://[::]:5555", False),
    ("tcp://eth0:5555", False), ("tcp://node01:5555", False), ("tcp://10.0.0.7:5555", False),
    ("ws://*:5555", False), ("epgm://eth0;239.192.1.1:5555", False), ("127.0.0.1:5555", False),
])
def test_loopback_addresses_are_told_from_reachable_ones(endpoint, local):
    assert is_loopback(endpoint) is local


def test_remote_evaluator_refuses_a_reachable_address_without_keys(seq, tmp_path):
    shape, cams = _rig(seq)
    with pytest.raises(ServiceError, match=r"--listen tcp://\*:0: refusing .* --auth-dir DIR .* --insecure"):
        RemoteEvaluator("tcp://*:0", shape, cams, log=lambda m: None)
    # with keys, or accepted as open on purpose, it binds
    assert CliRunner().invoke(cli, ["keys", str(tmp_path / "keys")]).exit_code == 0
    for kw in ({"auth_dir": tmp_path / "keys"}, {"insecure": True}):
        log = []
        with RemoteEvaluator("tcp://*:0", shape, cams, log=log.append, **kw) as ev:
            assert ev.endpoint.startswith("tcp://0.0.0.0:")
        assert any("--insecure: any peer" in line for line in log) == ("insecure" in kw), log


@pytest.mark.parametrize("argv", [
    ["coordinator", "{seq}", "--listen", "tcp://*:0", "--expect-workers", "1"],
    ["track", "{seq}", "--workers", "1", "--listen", "tcp://0.0.0.0:0"],
    ["track", "{seq}", "--listen", "tcp://[::]:0", "--expect-workers", "1"],
])
def test_cli_refuses_to_listen_without_keys_in_one_line(seq, tmp_path, argv):
    out = tmp_path / "tracks.npz"
    cmd = [a.format(seq=seq) for a in argv] + ["--out", str(out), "--max-frames", "1", *TRACK_ARGS]
    r = subprocess.run([sys.executable, "-m", "coordinator.cli", *cmd], cwd=ROOT, capture_output=True, text=True,
                       timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: --listen "), r.stderr
    assert "--auth-dir DIR" in lines[0] and "--insecure" in lines[0] and "phalanx keys" in lines[0]
    assert "Traceback" not in r.stderr and "started" not in r.stderr and not out.exists()


def test_cli_listens_with_insecure(seq, tmp_path):
    # --insecure lets the coordinator bind; it then waits for workers (none come: --wait-workers)
    out = tmp_path / "tracks.npz"
    r = CliRunner().invoke(cli, ["coordinator", str(seq), "--listen", "tcp://*:0", "--expect-workers", "1",
                                 "--insecure", "--wait-workers", "0.3", "--out", str(out), *TRACK_ARGS])
    assert r.exit_code == 1
    assert "--insecure: any peer that reaches tcp://0.0.0.0:" in r.output
    assert "Error: 0 of 1 expected workers registered" in r.output


# --- 2. under CURVE a worker is its connection's key ---------------------------------


@pytest.fixture(scope="module")
def curve_service(seq, keys):
    """A CURVE coordinator and its two real workers, shared by the forged routing ids."""
    with _shared_service(seq, auth_dir=keys) as service:
        yield service


@pytest.mark.parametrize("key_name", ["worker", "intruder"])
def test_a_forged_routing_id_takes_no_worker_over(seq, local, keys, curve_service, tmp_path, key_name):
    """An allowed key holder announces a real worker's routing id: libzmq ignores it,
    the real worker keeps its connection and the run is the run without it."""
    ctx = zmq.Context()
    seen = {}

    def forge(ev):
        real = ev.workers[0]
        peer = Peer(ctx, ev.endpoint, keys, key_name, routing_id=real.ident)
        try:
            _pump(ev, 10, peer.handshake_done)
            assert peer.handshake_done(), "the impostor's CURVE handshake never finished"
            peer.register(real.name)
            peer.send(Bye("taking over"))
            _pump(ev, 1.0)
            seen["workers"] = [(w.ident, w.name, w.key) for w in ev.workers]
            seen["real"] = (real.ident, real.name, real.key)
            seen["got"] = peer.recv(200)
        finally:
            peer.close()

    ev, service_log = curve_service
    try:
        log, tracks = _track(ev, service_log, seq, tmp_path / "tracks.npz", {1: forge})
    finally:
        ctx.term()
    assert seen["real"] in seen["workers"] and len(seen["workers"]) == 2, seen
    assert seen["got"] is None  # nothing was routed to the impostor
    assert not log.has("lost worker"), [line for line in log if "lost" in line]
    assert service_log.has("registered from host", "key clients/worker.key")
    _same_tracks(local, tracks)


def test_a_message_for_a_worker_that_comes_with_another_key_is_refused(seq, keys):
    shape, cams = _rig(seq)
    log = Log()
    ctx = zmq.Context()
    try:
        with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=FAST, auth_dir=keys, log=log) as ev:
            peer = Peer(ctx, ev.endpoint, keys, "worker")
            try:
                peer.register("p0")
                _pump(ev, 10, lambda: ev.workers)
                (w,) = ev.workers
                public = {name: zmq.auth.load_certificate(str(keys / "clients" / f"{name}.key"))[0].decode()
                          for name in ("worker", "intruder")}
                assert w.key == public["worker"]
                # what a connection of the other key would deliver under this worker's routing id
                ev._on_message(w.ident, encode(Bye("taking over"), ev.session), public["intruder"])
                ev._on_message(w.ident, encode(Bye("taking over"), ev.session), "")
                assert ev.workers == [w]
                peer.send(Pong(1))  # its own key still speaks for it
                _pump(ev, 0.3)
                assert ev.workers == [w]
            finally:
                peer.close()
    finally:
        ctx.term()
    assert log.has("worker p0 (cpu) registered from host impostor", "key clients/worker.key")
    assert log.has("message for worker p0 (cpu) refused: it comes with key clients/intruder.key, the worker "
                   "registered with key clients/worker.key")
    assert log.has("refused: it comes with no key")


# --- 3. results validated, requests answered by their owner only, names printable ----


def _bad_result(kind: str):
    def answer(msg):
        if not isinstance(msg, Eval):
            return []
        n, c = msg.poses.shape[0], len(msg.camera_indices)
        d = np.full((c, n), 5.0, np.float32)
        if kind == "negative":
            d[0, -1] = -1.0
        elif kind == "nan":
            d[0, 0] = np.nan
        elif kind == "shape":
            d = d[:, :-1]
        return [Result(msg.req, msg.frame, msg.camera_indices, msg.offset, d, msg.attempt)]
    return answer


@pytest.fixture(scope="module")
def plain_service(seq):
    """A coordinator and its two real workers, shared by the bad results: each
    impostor is dropped and its share goes back to the real workers."""
    with _shared_service(seq) as service:
        yield service


@pytest.mark.parametrize("kind, reason", [
    ("negative", "it sent a bad RESULT"), ("nan", "it sent a bad RESULT"),
    ("shape", "does not answer the request: shape"),
])
def test_a_bad_result_drops_its_worker_not_the_run(seq, local, plain_service, tmp_path, kind, reason):
    """An impostor joins camera 0 beside a real worker and answers with unusable
    distances: it is dropped at once, its share goes to the real worker."""
    peers = []

    def join(ev):
        peers.append(ScriptedWorker(ev.endpoint, _bad_result(kind)))
        _join(ev, peers[0])

    try:
        log, tracks = _track(*plain_service, seq, tmp_path / "tracks.npz", {1: join})
    finally:
        for p in peers:
            p.close()
    assert any(isinstance(m, Eval) for m in peers[0].received)
    assert log.has("lost worker impostor (cpu)", reason), [line for line in log if "impostor" in line]
    assert not log.has("lost worker local-") and not log.has("deadline")
    _same_tracks(local, tracks)


class Stalled(Hooked):
    """Holds one real worker stopped (SIGSTOP) from its next request until the
    impostor's forged answers to that request have been handled."""

    stalled = None  # (worker ident, its process, the impostor)
    forged_reqs: set = frozenset()
    handled = 0

    def _send_part(self, w, cams, offset, count, attempt):
        super()._send_part(w, cams, offset, count, attempt)
        if self.stalled is not None and w.ident == self.stalled[0] and not self.forged_reqs:
            req, peer = self._req, self.stalled[2]
            self.forged_reqs = {req}
            # an ERROR that would cancel it, and a RESULT that would answer it
            peer.forge.extend([Error("internal", "forged", req),
                               Result(req, self._frame, cams, offset, np.zeros((len(cams), count), np.float32),
                                      attempt)])

    def _on_message(self, ident, frames, user_id=""):
        super()._on_message(ident, frames, user_id)
        if self.stalled is not None and self.forged_reqs:
            try:
                header = decode_header(frames[0])
            except Exception:  # noqa: BLE001
                return
            if header["req"] in self.forged_reqs and header["op"] in ("ERROR", "RESULT") \
                    and ident != self.stalled[0]:
                self.handled += 1
                if self.handled == 2:
                    os.kill(self.stalled[1].pid, signal.SIGCONT)  # now it may answer its request
                    self.stalled = None


def test_error_and_result_for_another_workers_request_are_refused(seq, local, tmp_path):
    peers = []

    def join(ev):
        # the impostor gives up its own requests (legitimately: ERROR for its own
        # req), and forges an ERROR and a RESULT for a request of worker local-1
        peer = ScriptedWorker(ev.endpoint, lambda m: [Error("state", "cannot", m.req)] if isinstance(m, Eval)
                              else [])
        peers.append(peer)
        _join(ev, peer)
        victim = _worker_of(ev, "local-1")
        proc = ev.local_workers.procs[1]
        os.kill(proc.pid, signal.SIGSTOP)
        ev.stalled = (victim.ident, proc, peer)

    try:
        log, tracks = _run(seq, tmp_path / "tracks.npz", {1: join}, cls=Stalled)
    finally:
        for p in peers:
            p.close()
    assert log.has("ERROR for request", "from impostor (cpu) refused: that request was sent to local-1 (cpu)")
    assert log.has("RESULT", "from impostor (cpu) refused: that request was sent to local-1 (cpu)")
    assert not log.has("lost worker local-")
    _same_tracks(local, tracks)


@pytest.mark.parametrize("field, register", [
    ("name", dict(name="evil\n[coordinator] lost worker local-0 (cpu): forged")),
    ("name", dict(name="bell\x07")),
    ("name", dict(name="line\u2028separator")),
    ("name", dict(name="")),
    ("device", dict(device="cpu\x1b[2J")),
    ("capabilities.host", dict(host="node\r7")),
])
def test_names_with_control_characters_are_refused_at_register(seq, field, register):
    shape, cams = _rig(seq)
    log = Log()
    ctx = zmq.Context()
    try:
        with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=FAST, log=log) as ev:
            peer = Peer(ctx, ev.endpoint)
            try:
                kw = dict(register)
                peer.register(kw.pop("name", "impostor"), kw.pop("device", "cpu"), **kw)
                _pump(ev, 10, lambda: peer.sock.poll(0))
                err = peer.recv(1000)
            finally:
                peer.close()
            assert ev.workers == []
    finally:
        ctx.term()
    assert isinstance(err, Error) and err.code == "refused", err
    assert err.reason.startswith(f"REGISTER: {field} "), err.reason
    assert log.has("refused peer", f"REGISTER: {field} ")
    assert all(line.isprintable() for line in log), log  # no forged log line


def test_a_worker_that_registers_again_with_a_bad_name_is_lost_naming_the_field(seq):
    shape, cams = _rig(seq)
    log = Log()
    ctx = zmq.Context()
    try:
        with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=FAST, log=log) as ev:
            peer = Peer(ctx, ev.endpoint)
            try:
                peer.register("fine")
                _pump(ev, 10, lambda: bool(ev.workers))
                assert [w.name for w in ev.workers] == ["fine"]
                peer.register("fine\x1b[2J")
                err, end = None, time.monotonic() + 10
                while not isinstance(err, Error) and time.monotonic() < end:
                    _pump(ev, 0.2, lambda: peer.sock.poll(0))
                    while peer.sock.poll(0) and not isinstance(err, Error):
                        err = peer.recv(0)
            finally:
                peer.close()
            assert ev.workers == []
    finally:
        ctx.term()
    assert isinstance(err, Error) and err.code == "refused" and err.reason.startswith("REGISTER: name "), err
    assert log.has("lost worker fine", "it registered again with a bad name"), log


def test_a_worker_refuses_a_name_it_could_not_log(tmp_path):
    r = CliRunner().invoke(cli, ["worker", "--connect", "tcp://127.0.0.1:1", "--name", "a\nb"])
    assert r.exit_code == 1
    assert r.output.strip() == "Error: --name 'a\\nb': character 1 is '\\n', not printable (a worker's name " \
                               "goes into log lines)", r.output


class BareCoordinator(RawWorker):
    """A real worker process facing a bare ROUTER socket, which the test speaks for,
    registered; ``send`` encodes a message (of any protocol version)."""

    def __init__(self) -> None:
        super().__init__()
        self.register()

    def send(self, msg, version: int = PROTOCOL_VERSION) -> None:
        self.router.send_multipart([self.ident, *encode(msg, self.session, version)], copy=False)


OTHER_VERSION = PROTOCOL_VERSION + 98


def test_a_worker_ignores_messages_of_an_unknown_version_and_keeps_serving(seq):
    """Headers of another protocol version (any op) are reported and ignored;
    the worker's numbers are unchanged."""
    shape, cams = _rig(seq)
    with Sequence.open(seq) as sq:
        sils = sq.read_silhouettes(2)
        poses = (sq.truth().poses[2] + np.random.default_rng(4).normal(0, 3, (6, 27))).astype(np.float32)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(2, sils)
    expected = ref.evaluate(poses)
    other = OTHER_VERSION
    with BareCoordinator() as c:
        c.send(Ping(1), other)  # before CONFIGURE
        err = c.recv()
        assert isinstance(err, Error) and err.code == "version" and f"version {other}" in err.reason
        c.send(Configure(c.session, "w0", shape, [cam.name for cam in cams], (0, 1), cams, cams[0].size,
                         ChamferSettings()))
        c.send(Frame(2, (0, 1), sils))
        for msg in (Bye("forged goodbye"), Error("version", "forged refusal"), Eval(5, 2, (0, 1), 0, poses),
                    Frame(2, (0, 1), ~sils)):
            c.send(msg, other)
        c.send(Ping(2))
        answers = [c.recv() for _ in range(3)]  # ERROR for the EVAL and the FRAME, then the PONG
        assert [type(a) for a in answers] == [Error, Error, Pong] and answers[2].seq == 2, answers
        assert c.proc.poll() is None, "the worker exited"
        c.send(Eval(6, 2, (0, 1), 0, poses))
        res = c.recv()
        assert isinstance(res, Result) and res.req == 6
        np.testing.assert_array_equal(res.distances, expected)  # the forged FRAME was not taken
        c.send(Bye("test over"))
        assert c.proc.wait(30) == 0
    for op in ("PING", "BYE", "ERROR", "EVAL", "FRAME"):
        assert f"ignored a {op} it cannot read: peer speaks protocol version {other}" in c.log, (op, c.log)


def test_a_coordinator_of_another_version_refusing_the_register_ends_the_worker():
    with BareCoordinator() as c:
        c.send(Error("version", f"peer speaks protocol version {PROTOCOL_VERSION}, this side speaks version "
                                f"{OTHER_VERSION}"), OTHER_VERSION)
        assert c.proc.wait(30) == 2
    assert f"refused by the coordinator: peer speaks protocol version {OTHER_VERSION}" in c.log, c.log
    assert f"it says: peer speaks protocol version {PROTOCOL_VERSION}" in c.log


# --- 4. the coordinator waits for an answer as long as --wait-workers says ----------


def test_evaluate_waits_past_many_failed_tries_within_the_wait_bound(seq):
    """Five impostors in turn take every camera and answer with negative distances
    (each is dropped: no camera answered); then a real worker joins, and the same
    evaluate() returns its numbers instead of giving up after a fixed number of tries."""
    shape, cams = _rig(seq)
    with Sequence.open(seq) as sq:
        sils = sq.read_silhouettes(2)
        poses = (sq.truth().poses[2] + np.random.default_rng(5).normal(0, 3, (8, 27))).astype(np.float32)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(2, sils)
    expected = ref.evaluate(poses)
    log = Log()
    procs, errors = [], []

    def impostors_then_a_worker(endpoint):
        try:
            for i in range(5):
                peer = ScriptedWorker(endpoint, _bad_result("negative"), name=f"impostor-{i}")
                peer.start()
                # until the coordinator has dropped it for its answer
                end = time.monotonic() + 30
                while not log.has(f"lost worker impostor-{i} (cpu)") and time.monotonic() < end:
                    time.sleep(0.01)
                peer.close()
            procs.append(subprocess.Popen(worker_command(endpoint, "cpu", "real", timeout_s=30)))
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=FAST, log=log) as ev:
        driver = threading.Thread(target=impostors_then_a_worker, args=(ev.endpoint,), daemon=True)
        driver.start()
        try:
            ev.set_frame(2, sils)
            got = ev.evaluate(poses)
        finally:
            ev.say_goodbye()
            driver.join(30)
            for p in procs:
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert not errors, errors
    np.testing.assert_array_equal(got, expected)
    assert sum("lost worker impostor-" in line for line in log) == 5
    assert log.has("frame 2: no camera answered; waiting up to 60 s (--wait-workers)")
    assert log.has("worker real (cpu) registered")


def test_a_run_left_without_workers_ends_in_one_line_after_the_wait_bound(seq, tmp_path):
    addr, out = tmp_path / "addr.txt", tmp_path / "tracks.npz"
    coord = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "coordinator", str(seq), "--listen", "tcp://127.0.0.1:0",
         "--expect-workers", "1", "--wait-workers", "2", "--heartbeat", "0.2", "--out", str(out),
         "--address-file", str(addr), "--max-frames", "2", *TRACK_ARGS],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stderr=subprocess.PIPE, text=True)
    peer = None
    try:
        end = time.monotonic() + 60
        while not addr.exists():
            assert coord.poll() is None, coord.stderr.read()
            assert time.monotonic() < end, "the coordinator never wrote its address"
            time.sleep(0.05)
        # the only worker answers with negative distances: it is dropped, none comes back
        peer = ScriptedWorker(addr.read_text().strip(), _bad_result("negative"))
        peer.start()
        _, stderr = coord.communicate(timeout=60)
    finally:
        if coord.poll() is None:
            coord.kill()
            coord.wait()
        if peer is not None:
            peer.close()
    assert coord.returncode == 1, stderr
    assert "Traceback" not in stderr, stderr
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("Error: frame 0: no camera answered: no render worker connected to tcp://127.0.0.1:")
    assert last.endswith("within 2 s (--wait-workers)"), last
    assert "lost worker impostor (cpu): it sent a bad RESULT" in stderr


def test_evaluate_gives_up_on_workers_that_never_answer_after_the_wait_bound(seq):
    """A worker that stays but answers every request with ERROR: tried again each
    heartbeat until --wait-workers has passed, then one clear error."""
    shape, cams = _rig(seq)
    with Sequence.open(seq) as sq:
        sils = sq.read_silhouettes(1)
    log = Log()
    settings = RemoteSettings(heartbeat_s=0.2, heartbeat_timeout_s=5.0, deadline_s=20.0, wait_workers_s=1.5)
    peer = None
    with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=settings, log=log) as ev:
        peer = ScriptedWorker(ev.endpoint, lambda m: [Error("state", "cannot", m.req)] if isinstance(m, Eval)
                              else [])
        peer.start()
        try:
            ev.set_frame(1, sils)
            t0 = time.monotonic()
            with pytest.raises(ServiceError, match=r"frame 1: no camera answered within 1.5 s \(--wait-workers; "
                                                   r"\d+ tries, 1 workers registered at tcp://127.0.0.1:"):
                ev.evaluate(np.zeros((4, 27), np.float32))
            waited = time.monotonic() - t0
        finally:
            ev.say_goodbye(wait_s=0.5)
            peer.close()
    assert 1.5 <= waited < 10, waited
    tries = sum(isinstance(m, Eval) for m in peer.received)
    assert 3 < tries < 30, tries  # once a heartbeat, not a busy loop
