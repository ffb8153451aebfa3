"""Distributed tracking over real ZeroMQ sockets on 127.0.0.1 with real worker processes (Warp CPU)."""
from __future__ import annotations

import dataclasses
import json

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from click.testing import CliRunner

from common.camera import load_calibration
from common.hand import HandShape
from common.protocol import (
    MAX_HEADER_BYTES,
    PROTOCOL_VERSION,
    SEGMENTATION_CAPABILITY,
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
    encode,
)
from common.render import ChamferSettings
from common.segmentation import SkinSegmenter, load_colour, load_silhouettes, training_frames
from common.sequence import Sequence
from common.tracks import load_tracks
from coordinator.cli import main as cli
from worker.evaluators import LocalEvaluator
from coordinator.service.launch import LocalWorkers, run_distributed, worker_command
from coordinator.service.remote import RemoteEvaluator, RemoteSettings
from coordinator.synthesis.synth import SynthSettings, synthesize
from coordinator.track import TrackSettings, run_track
from service_helpers import FAST, TRACK, Log, RawWorker, sigint_default

pytestmark = pytest.mark.timeout(150)


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist") / "seq"
    synthesize(out, SynthSettings(transitions=6, frames_per_transition=6, num_cameras=2, image_size=48, seed=11),
               progress=False)
    return out


def _track_in_process(seq: Path, out: Path, frames: int):
    sq = Sequence.open(seq)
    ev = LocalEvaluator(HandShape.load(seq / "hand.toml"), load_calibration(sq.calibration_path), threads=1)
    run_track(seq, out, TrackSettings(max_frames=frames, **TRACK), evaluator=ev, progress=False, log=lambda m: None)
    return load_tracks(out)


@pytest.fixture(scope="module")
def local(seq, tmp_path_factory):
    """In-process tracking: what every distributed run must reproduce."""
    return _track_in_process(seq, tmp_path_factory.mktemp("local") / "tracks.npz", 4)


@pytest.fixture(scope="module")
def local6(seq, tmp_path_factory):
    """In-process tracking of 6 frames: what a run with a worker fault must reproduce."""
    return _track_in_process(seq, tmp_path_factory.mktemp("local6") / "tracks.npz", 6)


def _same_tracks(a, b) -> None:
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_allclose(a.poses, b.poses, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.chamfer, b.chamfer, rtol=1e-6)
    np.testing.assert_array_equal(a.cameras_used, b.cameras_used)
    assert a.complete and b.complete


def _wait(proc: subprocess.Popen, timeout: float) -> int:
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise


def test_cluster_halves_one_camera_per_worker(seq, local, tmp_path):
    addr, out = tmp_path / "addr.txt", tmp_path / "tracks.npz"
    coord = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "coordinator", str(seq), "--listen", "tcp://127.0.0.1:0",
         "--expect-workers", "2", "--out", str(out), "--address-file", str(addr), "--max-frames", "4",
         "--heartbeat", "0.2", *sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in TRACK.items()), [])],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    workers = []
    try:
        end = time.monotonic() + 60
        while not addr.exists():
            assert coord.poll() is None, coord.stderr.read()
            assert time.monotonic() < end, "the coordinator never wrote its address"
            time.sleep(0.05)
        address = addr.read_text().strip()
        assert address.startswith("tcp://127.0.0.1:")
        workers = [subprocess.Popen(worker_command(address, "cpu", f"node-{i}"), stderr=subprocess.PIPE,
                                    text=True) for i in range(2)]
        stdout, stderr = coord.communicate(timeout=120)
        assert coord.returncode == 0, stderr
        assert [_wait(w, 30) for w in workers] == [0, 0]
    finally:
        for p in [coord, *workers]:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert "comparisons/s" in stdout
    assert "serves cameras ['cam_0']" in stderr and "serves cameras ['cam_1']" in stderr
    _same_tracks(local, load_tracks(out))


def test_the_local_search_through_workers_refines_as_in_process(seq, local, tmp_path):
    """refine's batches (every group's candidates, then their steps together) go to
    the workers as the filter's do, and give the in-process numbers."""
    settings = TrackSettings(max_frames=4, **{**TRACK, "refine": 3})
    sq = Sequence.open(seq)
    ev = LocalEvaluator(HandShape.load(seq / "hand.toml"), load_calibration(sq.calibration_path), threads=1)
    run_track(seq, tmp_path / "here.npz", settings, evaluator=ev, progress=False, log=lambda m: None)
    here = load_tracks(tmp_path / "here.npz")
    run_distributed(seq, tmp_path / "there.npz", settings, workers=2, remote=FAST, progress=False, log=Log())
    _same_tracks(here, load_tracks(tmp_path / "there.npz"))
    assert here.settings["refine"] == 3
    # and it searched: the estimates are not the filter's alone
    assert not np.allclose(here.poses, local.poses)
    assert here.chamfer.mean() < local.chamfer.mean()


@pytest.mark.parametrize("spin_s", [None, 0.002])
def test_two_cameras_per_worker(seq, local, tmp_path, spin_s):
    log = Log()
    out = tmp_path / "tracks.npz"
    # spinning (coordinator and its local worker, common.netpoll) changes no number
    run_distributed(seq, out, TrackSettings(max_frames=4, **TRACK), workers=1,
                    remote=dataclasses.replace(FAST, spin_s=spin_s), progress=False, log=log)
    # the local workers are told to spin as long (None: each decides, and CPU workers do not)
    cmd = worker_command("tcp://127.0.0.1:1", "cpu", "w", spin_s=spin_s)
    assert ("--spin-ms" in cmd) == (spin_s is not None) and (not spin_s or cmd[cmd.index("--spin-ms") + 1] == "2")
    assert not log.has("spinning")  # "auto" over CPU workers does not spin
    assert log.has("serves cameras ['cam_0', 'cam_1']")
    assert log.has("comparisons/s over 1 workers")
    _same_tracks(local, load_tracks(out))


def test_two_workers_per_camera_through_track_cli(seq, local, tmp_path):
    out = tmp_path / "tracks.npz"
    args = ["track", str(seq), "--out", str(out), "--max-frames", "4", "--workers", "4", "--heartbeat", "0.2",
            *sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in TRACK.items()), [])]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "comparisons/s" in r.output
    assert r.output.count("serves cameras ['cam_0']") == 2 and r.output.count("serves cameras ['cam_1']") == 2
    _same_tracks(local, load_tracks(out))


class HookedEvaluator(RemoteEvaluator):
    """A real RemoteEvaluator that runs ``hook`` just before a chosen frame starts."""

    hook_frame: int = -1
    hook = None

    def set_frame(self, frame, silhouettes):
        if frame == self.hook_frame and self.hook is not None:
            self.hook()
            self.hook = None
        super().set_frame(frame, silhouettes)


def _hooked_run(seq, out, n_workers, frames, hook_frame, make_hook, settings=FAST, finish=None):
    sq = Sequence.open(seq)
    cams = load_calibration(sq.calibration_path)
    log = Log()
    with HookedEvaluator("tcp://127.0.0.1:*", HandShape.load(seq / "hand.toml"), cams, ChamferSettings(),
                         settings, log=log) as ev:
        with LocalWorkers(n_workers, ev.endpoint, "cpu", log=log, grace_s=3) as lw:
            try:
                ev.wait_for_workers(n_workers)
                ev.hook_frame = hook_frame
                ev.hook = lambda: make_hook(ev, lw)
                run_track(seq, out, TrackSettings(max_frames=frames, **TRACK), evaluator=ev, progress=False,
                          log=log)
            finally:
                if finish is not None:
                    finish()
                ev.say_goodbye()
    return log, load_tracks(out)


def _proc_of(ev, lw, camera):
    w = next(w for w in ev.workers if camera in w.cameras)
    return lw.procs[int(w.name.rsplit("-", 1)[1])]


def test_a_killed_workers_camera_is_taken_over_at_once(seq, local6, tmp_path):
    """Kill the worker of cam_1 at frame 2: the other worker takes cam_1 over in
    the same iteration, no frame is finished without it, and the poses are the
    fault-free run's."""
    def kill(ev, lw):
        p = _proc_of(ev, lw, 1)
        p.kill()
        p.wait()

    log, tracks = _hooked_run(seq, tmp_path / "tracks.npz", 2, 6, 2, kill)
    assert tracks.complete
    np.testing.assert_array_equal(tracks.frames, np.arange(6))
    assert tracks.cameras_used.all()
    assert log.has("lost worker local-") and log.has("takes over cameras ['cam_1']")
    assert not log.has("completing without cameras")
    _same_tracks(local6, tracks)


def test_a_stopped_worker_is_found_by_its_own_pace_and_covered(seq, local6, tmp_path):
    """SIGSTOP cam_1's worker at frame 3 until the run is over, with a 20 s
    --deadline and the default heartbeats: its deadline by then is its recent
    round trips' (at least 1 s) and it sends no beat, so it is lost within 2 s,
    the other worker takes cam_1, and the poses are the in-process run's.  (It
    is continued before the goodbye, which it then gets and leaves on.)"""
    stopped = []

    def stop(ev, lw):
        p = _proc_of(ev, lw, 1)
        os.kill(p.pid, signal.SIGSTOP)
        stopped.append((p, time.monotonic()))

    def finish():
        for p, _ in stopped:
            os.kill(p.pid, signal.SIGCONT)

    t0 = time.monotonic()
    log, tracks = _hooked_run(seq, tmp_path / "tracks.npz", 2, 6, 3, stop,
                              RemoteSettings(deadline_s=20.0, wait_workers_s=60.0), finish)
    assert stopped and tracks.complete and tracks.cameras_used.all()
    lost = [line for line in log if "missed its" in line and "nothing came from it for" in line]
    assert lost, list(log)
    limit = float(lost[0].split("missed its ")[1].split(" s deadline")[0])
    assert 1.0 <= limit <= 2.0, lost[0]
    assert log.has("takes over cameras ['cam_1']")
    assert time.monotonic() - t0 < 60
    _same_tracks(local6, tracks)


def test_a_worker_that_joins_later_takes_a_camera_back(seq, local6, tmp_path):
    """One worker serves both cameras; a second one registering at frame 2 takes
    one of them (the first is reconfigured), and the numbers stay in-process ones."""
    joined = []

    def join(ev, lw):
        proc = subprocess.Popen(worker_command(ev.endpoint, "cpu", "late"), stderr=subprocess.DEVNULL)
        joined.append(proc)
        end = time.monotonic() + 60
        while len(ev.workers) < 2 and time.monotonic() < end:
            ev._pump(0.1)

    try:
        log, tracks = _hooked_run(seq, tmp_path / "tracks.npz", 1, 6, 2, join)
    finally:
        for p in joined:  # the goodbye ends it; a stuck one is killed
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    assert tracks.complete and tracks.cameras_used.all()
    assert log.has("late", "serves cameras ['cam_1']") and log.has("serves cameras ['cam_0']")
    _same_tracks(local6, tracks)


def test_hung_worker_misses_the_deadline_and_its_work_is_resent(seq, local, tmp_path):
    stopped = []

    def hang(ev, lw):
        p = _proc_of(ev, lw, 0)
        os.kill(p.pid, signal.SIGSTOP)
        stopped.append(p)

    def finish():
        for p in stopped:
            p.kill()
            p.wait()

    settings = RemoteSettings(heartbeat_s=0.2, heartbeat_timeout_s=1.5, deadline_s=1.5, wait_workers_s=60.0)
    # three workers: two share camera 0 (the third that registers gets the camera with
    # the fewest workers, the first), and one of them hangs
    log, tracks = _hooked_run(seq, tmp_path / "tracks.npz", 3, 4, 1, hang, settings, finish)
    assert len(stopped) == 1
    assert log.has("lost worker", "missed its 1.5 s deadline") or log.has("lost worker", "no heartbeat reply") \
        or log.has("lost worker", "in its warm-up and nothing came from it for")
    assert log.has("re-sending poses", "cam_0", "attempt 2")
    # the other worker of camera 0 took the work over: nothing changes
    _same_tracks(local, tracks)


def _dealer(ctx, endpoint: str) -> zmq.Socket:
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(endpoint)
    return s


def _recv(sock: zmq.Socket, timeout_ms: int = 5000):
    assert sock.poll(timeout_ms), "no answer"
    return decode(sock.recv_multipart(copy=False))[1]


def _pump_until(ev: RemoteEvaluator, cond, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        ev._pump(0.05)


def test_bad_peers_are_refused_and_the_coordinator_keeps_serving(seq):
    sq = Sequence.open(seq)
    cams = load_calibration(sq.calibration_path)
    shape = HandShape.load(seq / "hand.toml")
    sils = sq.read_silhouettes(5)
    poses = (sq.truth().poses[5] + np.random.default_rng(0).normal(0, 3, (10, 27))).astype(np.float32)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(5, sils)
    expected = ref.evaluate(poses)
    log = Log()
    ctx = zmq.Context()
    with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=FAST, log=log) as ev:
        peer = _dealer(ctx, ev.endpoint)
        try:
            if True:
                # another protocol version
                peer.send_multipart(encode(Register("impostor", "cpu", {}, PROTOCOL_VERSION + 1),
                                           version=PROTOCOL_VERSION + 1))
                _pump_until(ev, lambda: peer.poll(0))
                err = _recv(peer)
                assert isinstance(err, Error) and err.code == "version"
                assert f"version {PROTOCOL_VERSION + 1}" in err.reason and f"version {PROTOCOL_VERSION}" in err.reason
                # garbage, a header over the limit, a truncated multipart message
                for frames, code in [([b"\xc1garbage"], "garbage"),
                                     ([b"\x00" * (MAX_HEADER_BYTES + 1)], "oversize"),
                                     (encode(Eval(1, 5, (0,), 0, poses), ev.session)[:1], "truncated")]:
                    peer.send_multipart(frames)
                    _pump_until(ev, lambda: peer.poll(0))
                    err = _recv(peer)
                    assert isinstance(err, Error) and err.code == code, err
                # a well-formed RESULT from a peer that never registered
                peer.send_multipart(encode(Result(1, 5, (0,), 0, expected[:1]), ev.session))
                _pump_until(ev, lambda: peer.poll(0))
                assert _recv(peer).code == "not_registered"
                # a frame over MAXMSGSIZE: libzmq drops that connection
                big = ctx.socket(zmq.DEALER)
                big.setsockopt(zmq.LINGER, 0)
                big.connect(ev.endpoint)
                big.send_multipart([b"x", b"\x00" * (ev.max_frame_bytes + 1)])
                _pump_until(ev, lambda: log.has("a connection closed"))
                big.close(0)
            # a real worker that speaks another version, then one that speaks ours
            old = subprocess.Popen(worker_command(ev.endpoint, "cpu", "old-worker") + ["--protocol-version", "99"],
                                   stderr=subprocess.PIPE, text=True)
            with LocalWorkers(1, ev.endpoint, "cpu", log=log, grace_s=3):
                try:
                    ev.wait_for_workers(1)
                    _pump_until(ev, lambda: old.poll() is not None, 60)
                    ev.set_frame(5, sils)
                    got = ev.evaluate(poses)
                finally:
                    ev.say_goodbye()
        finally:
            peer.close(0)
            ctx.term()
    assert old.returncode == 2
    assert "coordinator refused this worker: peer speaks protocol version 99, this side speaks version 1" \
        in old.stderr.read()
    np.testing.assert_array_equal(got, expected)
    assert log.has("refused", "protocol version 99", "version 1")
    assert log.has("refused", f"protocol version {PROTOCOL_VERSION + 1}")
    for code in ("garbage", "oversize", "truncated"):
        assert log.has("refused a malformed", f"({code})"), code
    assert [w.name for w in ev.workers] == [] and ev.comparisons == 2 * 10


def test_worker_answers_malformed_messages_and_keeps_working(seq):
    sq = Sequence.open(seq)
    cams = load_calibration(sq.calibration_path)
    shape = HandShape.load(seq / "hand.toml")
    sils = sq.read_silhouettes(3)
    poses = (sq.truth().poses[3] + np.random.default_rng(1).normal(0, 3, (6, 27))).astype(np.float32)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(3, sils)
    expected = ref.evaluate(poses)
    with RawWorker() as w:
        send, recv, session, proc = w.send, w.recv, w.session, w.proc
        reg = w.register()
        assert isinstance(reg, Register) and reg.name == "w0" and reg.protocol == PROTOCOL_VERSION
        send(b"\x93\x01\x02")  # a msgpack array, not a header map
        assert recv().code == "garbage"
        send(*encode(Eval(7, 3, (0,), 0, poses), session))
        err = recv()
        assert err.code == "state" and err.req == 7 and "CONFIGURE" in err.reason
        send(*encode(Configure(session, "w0", shape, [c.name for c in cams], (0, 1), cams, cams[0].size,
                               ChamferSettings()), session))
        send(*encode(Frame(3, (0, 1), sils), session))
        h = msgpack.unpackb(encode(Eval(8, 3, (0, 1), 0, poses), session)[0])
        h["payloads"] = [["float32", [6, 27]]]
        send(msgpack.packb(h), poses.tobytes()[:-4])  # four bytes short
        err = recv()
        assert err.code == "length" and err.req == 8
        send(*encode(Eval(9, 3, (0, 1), 0, poses), session))
        res = recv()
        assert isinstance(res, Result) and res.req == 9
        np.testing.assert_array_equal(res.distances, expected)
        send(*encode(Eval(10, 4, (1,), 0, poses), session))
        assert recv().code == "state"  # frame 4 never arrived
        send(*encode(Ping(5), session))
        pong = recv()
        assert isinstance(pong, Pong) and pong.seq == 5
        send(*encode(Bye("test over"), session))
        assert _wait(proc, 30) == 0
    err_text = w.log
    assert "malformed message refused (garbage)" in err_text
    assert "malformed message refused (length)" in err_text
    assert "EVAL refused: not configured yet" in err_text


def test_curve_admits_only_holders_of_the_session_keys(seq, tmp_path):
    runner = CliRunner()
    keys, other = tmp_path / "keys", tmp_path / "other"
    for d in (keys, other):
        r = runner.invoke(cli, ["keys", str(d)])
        assert r.exit_code == 0, r.output
    assert (keys / "server.key").exists() and (keys / "clients" / "worker.key").exists()
    # the intruder knows the server's public key, but its own key was never allowed
    shutil.copy(keys / "server.key", other / "server.key")
    sq = Sequence.open(seq)
    cams = load_calibration(sq.calibration_path)
    shape = HandShape.load(seq / "hand.toml")
    log = Log()
    with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=FAST, auth_dir=keys, log=log) as ev:
        intruder = subprocess.Popen(worker_command(ev.endpoint, "cpu", "intruder", str(other)),
                                    stderr=subprocess.PIPE, text=True)
        with LocalWorkers(1, ev.endpoint, "cpu", auth_dir=str(keys), log=log, grace_s=3):
            try:
                ev.wait_for_workers(1)
                _pump_until(ev, lambda: intruder.poll() is not None, 60)
                ev.set_frame(0, sq.read_silhouettes(0))
                d = ev.evaluate(sq.truth().poses[:3].astype(np.float32))
            finally:
                ev.say_goodbye()
    assert intruder.returncode == 3
    assert "coordinator refused our CURVE key" in intruder.stderr.read()
    assert log.has("CURVE: refused a client", "DENIED")
    assert log.has("CURVE authentication failed")
    assert [w for w in ev.workers] == [] and np.all(np.isfinite(d)) and d.shape == (2, 3)


def test_ctrl_c_takes_the_local_workers_down(seq, tmp_path):
    cmd = [sys.executable, "-m", "coordinator.cli", "track", str(seq), "--out", str(tmp_path / "t.npz"),
           "--workers", "2", "--model", "constrained", "--particles", "2048", "--repeat", "5", "--init", "truth"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=sigint_default)
    try:
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if sum("serves cameras" in s for s in seen) == 2:
                break
        assert sum("serves cameras" in s for s in seen) == 2, "".join(seen)
        time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
        assert _wait(proc, 30) != 0
        end = time.monotonic() + 15
        while True:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break  # nothing of the session is left
            assert time.monotonic() < end, "worker processes outlived the coordinator"
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


# --- colour frames segmented on the workers -----------------------------------------


@pytest.fixture(scope="module")
def rgb(tmp_path_factory) -> tuple[Path, Path]:
    """An rgb take of the rig of ``seq`` and a skin segmenter trained on every other frame of it."""
    root = tmp_path_factory.mktemp("rgb")
    synthesize(root / "seq", SynthSettings(kind="rgb", transitions=6, frames=8, num_cameras=2, image_size=48,
                                           seed=11), progress=False)
    SkinSegmenter().fit(training_frames(Sequence.open(root / "seq"), range(0, 8, 2))).save(root / "seg.npz")
    return root / "seq", root / "seg.npz"


def test_rgb_segmented_on_the_workers_tracks_like_in_process(rgb, tmp_path):
    seq, seg = rgb
    settings = TrackSettings(max_frames=4, segmenter=str(seg), **TRACK)
    sq = Sequence.open(seq)
    ev = LocalEvaluator(HandShape.load(seq / "hand.toml"), load_calibration(sq.calibration_path), threads=1)
    run_track(seq, tmp_path / "local.npz", settings, evaluator=ev, progress=False, log=lambda m: None)
    log = Log()
    run_distributed(seq, tmp_path / "remote.npz", settings, workers=2, remote=FAST, progress=False, log=log)
    assert log.has("colour frames segmented on the workers")
    assert log.has("serves cameras ['cam_0'], segmenting its colour frames")
    assert log.has("serves cameras ['cam_1'], segmenting its colour frames")
    assert log.has("colour frames are segmented by the render workers")
    local, remote = load_tracks(tmp_path / "local.npz"), load_tracks(tmp_path / "remote.npz")
    np.testing.assert_array_equal(local.poses, remote.poses)
    _same_tracks(local, remote)
    assert remote.settings["segment_on"] == "worker"


def test_rgb_segmented_on_the_coordinator_through_track_cli(rgb, tmp_path):
    seq, seg = rgb
    args = ["--max-frames", "3", "--segmenter", str(seg), "--heartbeat", "0.2",
            *sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in TRACK.items()), [])]
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(tmp_path / "local.npz"), *args])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(tmp_path / "remote.npz"), "--workers", "1",
                                 "--segment-on", "coordinator", *args])
    assert r.exit_code == 0, r.output
    assert "serves cameras ['cam_0', 'cam_1']\n" in r.output and "colour frames" not in r.output
    remote = load_tracks(tmp_path / "remote.npz")
    assert remote.settings["segment_on"] == "coordinator"
    _same_tracks(load_tracks(tmp_path / "local.npz"), remote)


def test_rgb_without_a_segmenter_fails_before_any_worker_starts(rgb, tmp_path):
    log = Log()
    with pytest.raises(ValueError, match="needs a skin segmenter"):
        run_distributed(rgb[0], tmp_path / "t.npz", TrackSettings(**TRACK), workers=2, remote=FAST,
                        progress=False, log=log)
    assert not log.has("started") and not (tmp_path / "t.npz").exists()
    with pytest.raises(ValueError, match="segment_on"):
        TrackSettings(segment_on="gpu", **TRACK)


def _until(sock: zmq.Socket, kind: type, ev: RemoteEvaluator):
    """The next message of ``kind`` a fake worker gets (PINGs are skipped)."""
    end = time.monotonic() + 10
    while time.monotonic() < end:
        ev._pump(0.01)
        if sock.poll(50):
            msg = decode(sock.recv_multipart(copy=False))[1]
            if isinstance(msg, kind):
                return msg
            assert isinstance(msg, (Ping, Frame)), msg
    raise AssertionError(f"no {kind.__name__} came")


def test_only_workers_that_can_segment_get_colour_frames(rgb):
    seq, seg_path = rgb
    sq = Sequence.open(seq)
    cams = load_calibration(sq.calibration_path)
    seg = SkinSegmenter.load(seg_path)
    colour = load_colour(sq, 5)
    log = Log()
    ctx = zmq.Context()
    with RemoteEvaluator("tcp://127.0.0.1:*", HandShape.load(seq / "hand.toml"), cams, settings=FAST, log=log,
                         segmenter=seg) as ev:
        new, old = _dealer(ctx, ev.endpoint), _dealer(ctx, ev.endpoint)
        try:
            assert ev.segments_colour and ev.max_frame_bytes > 3 * 2 * 48 * 48
            new.send_multipart(encode(Register("new", "cpu", {"instance": "1", "segmentation":
                                                              SEGMENTATION_CAPABILITY})))
            _pump_until(ev, lambda: len(ev.workers) == 1)
            # a worker of before colour frames: no such capability
            old.send_multipart(encode(Register("old", "cpu", {"instance": "2"})))
            _pump_until(ev, lambda: len(ev.workers) == 2)
            ev.set_frame(5, colour)
            cfg_new, frame_new = _until(new, Configure, ev), _until(new, Frame, ev)
            cfg_old, frame_old = _until(old, Configure, ev), _until(old, Frame, ev)
            with pytest.raises(ValueError, match=r"colour: expected shape \(2, 48, 48, 3\) uint8"):
                ev.set_frame(6, colour[:, :, :40])
        finally:
            new.close(0)
            old.close(0)
    ctx.term()
    assert cfg_new.camera_indices == (0,) and cfg_new.segmenter.cameras == ("cam_0",)
    np.testing.assert_array_equal(cfg_new.segmenter.tables, seg.decision_tables(["cam_0"]).tables)
    assert frame_new.silhouettes is None and frame_new.frame == 5
    np.testing.assert_array_equal(frame_new.colour, colour[:1])
    assert cfg_old.camera_indices == (1,) and cfg_old.segmenter is None
    assert frame_old.colour is None
    np.testing.assert_array_equal(frame_old.silhouettes, load_silhouettes(sq, 5, ["cam_1"], seg))
    assert log.has("worker new (cpu) serves cameras ['cam_0'], segmenting its colour frames")
    assert log.has("worker old (cpu) serves cameras ['cam_1'] (it cannot segment colour frames")


def test_worker_refuses_bad_segmenters_and_colour_frames_and_keeps_serving(rgb):
    seq, seg_path = rgb
    sq = Sequence.open(seq)
    cams = load_calibration(sq.calibration_path)
    shape = HandShape.load(seq / "hand.toml")
    seg = SkinSegmenter.load(seg_path)
    colour = load_colour(sq, 3)
    poses = (sq.truth().poses[3] + np.random.default_rng(2).normal(0, 3, (6, 27))).astype(np.float32)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(3, load_silhouettes(sq, 3, None, seg))
    expected = ref.evaluate(poses)
    names = [c.name for c in cams]
    w = RawWorker()
    send, recv, session, proc = w.send, w.recv, w.session, w.proc

    def configure(tables=None):
        return encode(Configure(session, "w0", shape, names, (0, 1), cams, cams[0].size, ChamferSettings(),
                                segmenter=tables), session)

    def retyped(frames, dtype, shape_):
        # the CONFIGURE of good tables, its payload announced and sent as another array
        h = msgpack.unpackb(frames[0])
        h["payloads"] = [[dtype, shape_]]
        return [msgpack.packb(h), np.ones(shape_, np.dtype(dtype)).tobytes()]

    def ping(seq_no):
        send(*encode(Ping(seq_no), session))
        pong = recv()
        assert isinstance(pong, Pong) and pong.seq == seq_no, pong

    def refused(code, *parts):
        err = recv()
        assert isinstance(err, Error) and err.code == code and all(p in err.reason for p in parts), err
        ping(len(parts))  # still serving

    with w:
        reg = w.register()
        assert reg.capabilities["segmentation"] == SEGMENTATION_CAPABILITY
        good = configure(seg.decision_tables(names))
        # a worker configured without a segmenter takes no colour frames
        send(*configure())
        send(*encode(Frame(3, (0, 1), colour=colour), session))
        refused("state", "FRAME", "colour", "no segmenter")
        # tables of the wrong dtype or shape, and for other cameras
        send(*retyped(good, "float32", [2, 64, 64, 64]))
        refused("dtype", "CONFIGURE", "segmenter.skin_tables", "float32")
        send(*retyped(good, "uint8", [2, 64, 64, 32]))
        refused("shape", "CONFIGURE", "segmenter.skin_tables", "(2, 64, 64, 32)")
        send(*retyped(good, "uint8", [1, 64, 64, 64]))
        refused("shape", "segmenter.skin_tables", "(1, 64, 64, 64)")
        h = msgpack.unpackb(good[0])
        h["body"]["segmenter"]["cameras"] = ["cam_1", "cam_0"]
        send(msgpack.packb(h), good[1])
        refused("field", "segmenter.cameras", "['cam_0', 'cam_1']")
        # the same colour frames, once the tables came
        send(*good)
        h = msgpack.unpackb(encode(Frame(3, (0, 1), colour=colour), session)[0])
        h["payloads"] = [["uint8", [2, 48, 48, 4]]]
        send(msgpack.packb(h), np.zeros((2, 48, 48, 4), np.uint8).tobytes())
        refused("shape", "FRAME", "colour", "(2, 48, 48, 4)")
        send(*encode(Frame(3, (0, 1), colour=np.ascontiguousarray(colour[:, :40])), session))
        refused("state", "FRAME", "colour", "48x48x3", "(40, 48, 3)")
        send(*encode(Frame(3, (0, 1), colour=colour), session))
        send(*encode(Eval(9, 3, (0, 1), 0, poses), session))
        res = recv()
        assert isinstance(res, Result) and res.req == 9, res
        np.testing.assert_array_equal(res.distances, expected)
        send(*encode(Bye("test over"), session))
        assert _wait(proc, 30) == 0
    err_text = w.log
    assert "FRAME refused: colour: this worker's CONFIGURE carried no segmenter" in err_text
    assert "malformed message refused (dtype)" in err_text and "malformed message refused (shape)" in err_text
    assert "segmenting colour frames here" in err_text


def test_render_worker_whole_and_subset_requests_give_the_in_process_numbers():
    """A worker answers an EVAL for all its cameras with one launch and one for a
    subset with per-camera evaluators; frames may come for all cameras or some."""
    from common.protocol import Configure, Eval, Frame
    from coordinator.bench.scene import bench_scene
    from worker.evaluators import LocalEvaluator
    from worker.server import RenderWorker, StateError

    scene = bench_scene(40, 12, num_cameras=4, seed=5)
    second = bench_scene(40, 12, num_cameras=4, seed=6).sils
    cams, names = scene.cameras, [c.name for c in scene.cameras]
    own = (0, 2, 3)
    rw = RenderWorker("cpu", threads=1)
    rw.configure(Configure("s", "w0", scene.shape, names, own, [cams[c] for c in own], cams[0].size,
                           ChamferSettings()))
    local = LocalEvaluator(scene.shape, cams, ChamferSettings(), threads=1)
    poses = scene.poses
    try:
        rw.set_frame(Frame(1, own, silhouettes=scene.sils[list(own)]))
        local.set_frame(1, scene.sils)
        expected = local.evaluate(poses)
        np.testing.assert_array_equal(rw.evaluate(Eval(1, 1, own, 0, poses)), expected[list(own)])
        np.testing.assert_array_equal(rw.evaluate(Eval(2, 1, (3, 0), 0, poses)), expected[[3, 0]])
        # a new frame for one camera only: the others still hold frame 1
        rw.set_frame(Frame(2, (2,), silhouettes=second[[2]]))
        mixed = scene.sils.copy()
        mixed[2] = second[2]
        local.set_frame(2, mixed)
        expected2 = local.evaluate(poses)
        np.testing.assert_array_equal(rw.evaluate(Eval(3, 2, (2,), 0, poses)), expected2[[2]])
        with pytest.raises(StateError, match="hold frame"):
            rw.evaluate(Eval(4, 2, own, 0, poses))
        # the rest of frame 2 in its own FRAME: a whole request now uploads all three at once
        rw.set_frame(Frame(2, (0, 3), silhouettes=mixed[[0, 3]]))
        np.testing.assert_array_equal(rw.evaluate(Eval(5, 2, own, 0, poses)), expected2[list(own)])
        np.testing.assert_array_equal(rw.evaluate(Eval(6, 2, (0,), 0, poses)), expected2[[0]])
        with pytest.raises(StateError, match="not this worker's"):
            rw.evaluate(Eval(7, 2, (1,), 0, poses))
    finally:
        rw.close()
        local.close()


def test_traced_run_splits_each_round_trip_into_steps(seq, local, tmp_path):
    from coordinator.bench.trace_report import STEPS, load_marks, main as trace_report, steps_ms

    where = tmp_path / "trace"
    out = tmp_path / "tracks.npz"
    # the coordinator here and, through its --trace, its local worker
    run_distributed(seq, out, TrackSettings(max_frames=4, **TRACK), workers=1,
                    remote=dataclasses.replace(FAST, trace_dir=str(where)), progress=False, log=Log())
    _same_tracks(local, load_tracks(out))  # tracing changes nothing
    assert sorted(p.name.split("-")[0] for p in where.glob("*.jsonl")) == ["coordinator", "worker"]
    marks = load_marks(where)
    steps = steps_ms(marks)
    iterations = 4 * TRACK["repeat"] + 4  # the filter's batches and each frame's estimate
    chain = [label for label, _, _ in STEPS[:-1]]
    assert all(steps[k]["requests"] == iterations for k in chain + ["the whole evaluate"])
    # one worker, one request a call: the steps follow each other and add up to the call
    assert sum(steps[k]["mean_ms"] for k in chain) == pytest.approx(steps["the whole evaluate"]["mean_ms"])
    assert all(steps[k]["median_ms"] >= 0 for k in chain)
    assert steps["worker: a FRAME (silhouettes in, tables built)"]["requests"] == 4
    r = CliRunner().invoke(trace_report, [str(where), "--json", str(tmp_path / "steps.json")])
    assert r.exit_code == 0 and "worker: evaluation" in r.output
    assert json.loads((tmp_path / "steps.json").read_text()).keys() == steps.keys()
    (tmp_path / "empty").mkdir()
    r = CliRunner().invoke(trace_report, [str(tmp_path / "empty")])
    assert r.exit_code != 0 and "no *.jsonl trace files" in r.output


def test_traced_run_with_two_workers_names_calls_and_frames_apart(seq, tmp_path):
    from coordinator.bench.trace_report import load_marks, steps_ms

    where = tmp_path / "trace"
    run_distributed(seq, tmp_path / "tracks.npz", TrackSettings(max_frames=3, **TRACK), workers=2,
                    remote=dataclasses.replace(FAST, trace_dir=str(where)), progress=False, log=Log())
    steps = steps_ms(load_marks(where))
    calls = 3 * TRACK["repeat"] + 3
    # a call sends a request to each worker: every call still has its whole and its after-the-last rows
    assert steps["the whole evaluate"]["requests"] == steps["coordinator: after the last result"]["requests"] == calls
    assert steps["worker: evaluation (its kernels)"]["requests"] == 2 * calls
    assert steps["coordinator: after the last result"]["median_ms"] >= 0
    # each worker's FRAMEs are its own
    assert steps["worker: a FRAME (silhouettes in, tables built)"]["requests"] == 2 * 3


def test_a_trace_that_cannot_be_written_is_reported_not_raised(tmp_path, capsys):
    from common.trace import Trace

    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    t = Trace("worker", blocker / "trace")
    t.mark("w_recv", 1)
    t.close()  # no exception
    assert "cannot write" in capsys.readouterr().err and not t.enabled


def test_auto_spin_follows_the_registered_workers(seq):
    from common.netpoll import AUTO_SPIN_S

    sq = Sequence.open(seq)
    log = Log()
    ctx = zmq.Context()
    with RemoteEvaluator("tcp://127.0.0.1:*", HandShape.load(seq / "hand.toml"), load_calibration(sq.calibration_path),
                         settings=FAST, log=log) as ev:
        peers = []
        try:
            for name, device in [("gpu-a", "cuda:0"), ("gpu-b", "cuda:1")]:
                peers.append(_dealer(ctx, ev.endpoint))
                peers[-1].send_multipart(encode(Register(name, device, {"host": "elsewhere", "instance": name})))
                _pump_until(ev, lambda: len(ev.workers) == len(peers))
            # every worker renders on CUDA (on another host): spin while results are due
            assert ev.spin_s == AUTO_SPIN_S and log.has("spinning 5 ms")
            peers.append(_dealer(ctx, ev.endpoint))
            peers[-1].send_multipart(encode(Register("cpu-c", "cpu", {"host": "elsewhere", "instance": "c"})))
            _pump_until(ev, lambda: len(ev.workers) == 3)
            # a CPU worker joined: its kernels want the cores
            assert ev.spin_s == 0.0 and log.has("no longer spinning")
        finally:
            for p in peers:
                p.close(0)
    ctx.term()
    with RemoteEvaluator("tcp://127.0.0.1:*", HandShape.load(seq / "hand.toml"), load_calibration(sq.calibration_path),
                         settings=dataclasses.replace(FAST, spin_s=0.0), log=log) as ev:
        assert ev.spin_s == 0.0  # a given value is kept


def test_local_workers_get_the_kernel_overrides(seq, local, tmp_path, capfd):
    cmd = worker_command("tcp://127.0.0.1:1", "cpu", "w", kernel={"coarse": 2, "fast_math": False})
    assert cmd[-4:] == ["--kernel", "coarse=2", "--kernel", "fast_math=false"] and cmd.index("worker") < len(cmd) - 4
    assert "--kernel" not in worker_command("tcp://127.0.0.1:1", "cpu", "w")
    # a real run: `phalanx track --workers 1 --kernel coarse=2` against the same flags in process
    args = ["track", str(seq), "--max-frames", "4", "--heartbeat", "0.2", "--kernel", "coarse=2",
            *sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in TRACK.items()), [])]
    r = CliRunner().invoke(cli, [*args, "--workers", "1", "--out", str(tmp_path / "remote.npz")])
    assert r.exit_code == 0, r.output
    # the worker's own log (its stderr is this process's): the config it built at the rig's 48 px
    assert "kernel layout=sweep-raster-mask, block_dim=1, coarse=2," in capfd.readouterr().err
    r = CliRunner().invoke(cli, [*args, "--out", str(tmp_path / "local.npz")])
    assert r.exit_code == 0, r.output
    remote, in_process = load_tracks(tmp_path / "remote.npz"), load_tracks(tmp_path / "local.npz")
    _same_tracks(in_process, remote)
    assert remote.settings["kernel"] == in_process.settings["kernel"] == {"coarse": 2}
    assert in_process.settings["kernel_config"]["coarse"] == 2 and "kernel_config" not in remote.settings
    # and as the default tiling (coarse 1 at 48 px) tracks: the tiles change the order of a
    # distance's sums, so its last float bits (test_pose_chamfer.test_tilings_agree), which
    # move the weighted estimate by about 3e-7 here, within _same_tracks' tolerance
    _same_tracks(local, in_process)


def test_local_workers_take_the_gpus_in_turn():
    """Worker i on GPU i mod the GPUs: all Warp sees (here a count of 3), or
    --gpus; bad lists and --gpus off CUDA refused by name."""
    from coordinator.service.launch import worker_devices

    assert worker_devices(5, "cuda", count=3) == ["cuda:0", "cuda:1", "cuda:2", "cuda:0", "cuda:1"]
    assert worker_devices(4, "cuda", [2, 0], count=3) == ["cuda:2", "cuda:0", "cuda:2", "cuda:0"]
    assert worker_devices(2, "cpu") == ["cpu", "cpu"]
    for gpus, match in (([3], "0 to 2"), ([1, 1], "distinct")):
        with pytest.raises(ValueError, match=match):
            worker_devices(2, "cuda", gpus, count=3)
    with pytest.raises(ValueError, match="no CUDA device"):
        worker_devices(2, "cuda", count=0)
    with pytest.raises(ValueError, match="--gpus"):
        worker_devices(2, "cpu", [0])
    r = CliRunner().invoke(cli, ["track", "seq-that-is-not-there", "--out", "t.npz", "--workers", "2",
                                 "--gpus", "0,x"])
    assert r.exit_code == 2 and "--gpus" in r.output
