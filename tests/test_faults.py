"""The service under faults, with real worker processes on 127.0.0.1: a dead
worker's connection loses it at once (the socket monitor), the heartbeat finds
an idle one that stopped within its bound, and neither trips on the first
frame's kernel compiles."""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from common.camera import load_calibration
from common.hand import HandShape
from common.sequence import Sequence
from coordinator.service.launch import LocalWorkers
from coordinator.service.remote import RemoteEvaluator, RemoteSettings
from coordinator.synthesis.synth import SynthSettings, synthesize
from worker.evaluators import LocalEvaluator

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("faults") / "seq"
    synthesize(out, SynthSettings(num_cameras=2, image_size=48, frames=8, seed=5), progress=False)
    return out


class TimedLog(list):
    """A ``log`` callable that keeps (monotonic time, line)."""

    def __call__(self, line: str) -> None:
        self.append((time.monotonic(), line))

    def first(self, *parts: str) -> tuple[float, str] | None:
        return next(((t, line) for t, line in self if all(p in line for p in parts)), None)


class NoSourceFd(RemoteEvaluator):
    """A coordinator that cannot tell which connection a REGISTER came in on
    (as where libzmq has no ZMQ_SRCFD): a closed connection makes it PING every worker."""

    def _source_fd(self, frame):
        return None


def _rig(seq: Path):
    sq = Sequence.open(seq)
    cams = load_calibration(sq.calibration_path)
    shape = HandShape.load(seq / "hand.toml")
    poses = (sq.truth().poses[3] + np.random.default_rng(2).normal(0, 3, (12, 27))).astype(np.float32)
    return sq, cams, shape, poses


def _pump_until(ev, cond, timeout: float) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        ev._pump(0.01)


@pytest.mark.parametrize("kind", [RemoteEvaluator, NoSourceFd], ids=["connection-named", "probed"])
def test_a_killed_worker_is_lost_from_the_socket_monitor_at_once(seq, kind):
    """SIGKILL a serving worker while no heartbeat is due for 30 s and none is
    judged for 60: its closed connection alone loses it, within a fraction of a
    second, and the other worker takes its camera over with the same numbers."""
    sq, cams, shape, poses = _rig(seq)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(3, sq.read_silhouettes(3))
    expected = ref.evaluate(poses)
    log = TimedLog()
    slow = RemoteSettings(heartbeat_s=30.0, heartbeat_timeout_s=60.0, deadline_s=60.0, wait_workers_s=60.0)
    with kind("tcp://127.0.0.1:*", shape, cams, settings=slow, log=log) as ev:
        with LocalWorkers(2, ev.endpoint, "cpu", log=log, grace_s=3) as lw:
            try:
                ev.wait_for_workers(2)
                ev.set_frame(3, sq.read_silhouettes(3))
                np.testing.assert_array_equal(ev.evaluate(poses), expected)
                victim = next(w for w in ev.workers if w.cameras == (1,))
                proc = lw.procs[int(victim.name.rsplit("-", 1)[1])]
                killed_at = time.monotonic()
                os.kill(proc.pid, signal.SIGKILL)
                _pump_until(ev, lambda: log.first("lost worker", victim.name), 10)
                lost_at, line = log.first("lost worker", victim.name)
                got = ev.evaluate(poses)
                answered = ev.last_cameras_answered
            finally:
                ev.say_goodbye()
    assert lost_at - killed_at < 0.5, (lost_at - killed_at, line)
    reason = "its connection closed" if kind is RemoteEvaluator else "cannot send PING"
    assert reason in line, line
    assert log.first("takes over cameras ['cam_1']")
    assert answered.all()
    np.testing.assert_array_equal(got, expected)


def test_an_idle_stopped_worker_is_lost_within_the_default_heartbeat_bound(seq):
    """With the default liveness settings, a worker SIGSTOPped while idle (between
    frames) is lost within heartbeat_timeout_s + heartbeat_s, at most 1 s (and
    0.2 s for the scheduling of two busy cores), and its first frame (kernel
    loads, its warm-up) tripped nothing."""
    sq, cams, shape, poses = _rig(seq)
    log = TimedLog()
    s = RemoteSettings()
    assert s.heartbeat_timeout_s + s.heartbeat_s <= 1.0 and s.heartbeat_s <= s.heartbeat_timeout_s / 2
    with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=s, log=log) as ev:
        with LocalWorkers(2, ev.endpoint, "cpu", log=log, grace_s=3) as lw:
            stopped = None
            try:
                ev.wait_for_workers(2)
                for f in range(3):
                    ev.set_frame(f, sq.read_silhouettes(f))
                    for _ in range(3):
                        ev.evaluate(poses)
                assert not log.first("lost worker"), [line for _, line in log]
                victim = next(w for w in ev.workers if w.cameras == (1,))
                # idle: it has answered a PING sent after its last FRAME
                _pump_until(ev, lambda: victim.setup_seq is None and victim.ping_sent_at is None, 5)
                stopped = lw.procs[int(victim.name.rsplit("-", 1)[1])]
                stopped_at = time.monotonic()
                os.kill(stopped.pid, signal.SIGSTOP)
                _pump_until(ev, lambda: log.first("lost worker", victim.name), 10)
                lost_at, line = log.first("lost worker", victim.name)
            finally:
                if stopped is not None:
                    os.kill(stopped.pid, signal.SIGCONT)
                ev.say_goodbye()
    assert "no heartbeat reply" in line, line
    assert lost_at - stopped_at <= s.heartbeat_timeout_s + s.heartbeat_s + 0.2, (lost_at - stopped_at, line)
    assert log.first("takes over cameras ['cam_1']")


def test_the_liveness_options_default_to_the_settings_defaults():
    from coordinator.cli.live import live
    from coordinator.cli.track import coordinator, track

    s = RemoteSettings()
    for command in (track, coordinator, live):
        defaults = {p.name: p.default for p in command.params}
        for name in ("heartbeat_s", "heartbeat_timeout_s", "deadline_s", "wait_workers_s", "peer_rate"):
            assert defaults[name] == getattr(s, name), (command.name, name)


def test_a_worker_compiling_its_kernels_is_not_taken_for_dead(seq, tmp_path):
    """A worker that joins with an empty kernel cache compiles its kernels on its
    CONFIGURE, seconds in which it answers no PING, while the coordinator, between
    frames, has no request open to it: neither the default 0.8 s heartbeat
    timeout nor a 1 s --deadline, shorter than the compile, may lose it (it
    beats while it compiles), and it then serves."""
    import subprocess

    from coordinator.service.launch import worker_command

    sq, cams, shape, poses = _rig(seq)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(3, sq.read_silhouettes(3))
    expected = ref.evaluate(poses)
    log = TimedLog()
    env = dict(os.environ, WARP_CACHE_PATH=str(tmp_path / "empty-kernel-cache"))
    s = RemoteSettings(deadline_s=1.0)
    with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=s, log=log) as ev:
        with LocalWorkers(1, ev.endpoint, "cpu", log=log, grace_s=3):
            late = None
            try:
                ev.wait_for_workers(1)
                ev.set_frame(3, sq.read_silhouettes(3))
                ev.evaluate(poses)
                # two kernel threads: the evaluator loads (here: compiles) its kernels when made
                late = subprocess.Popen(worker_command(ev.endpoint, "cpu", "cold", timeout_s=30, threads=2),
                                        env=env, stderr=subprocess.DEVNULL)
                _pump_until(ev, lambda: log.first("worker cold (cpu) serves cameras"), 60)
                configured_at = time.monotonic()
                cold = next(w for w in ev.workers if w.name == "cold")
                _pump_until(ev, lambda: cold.setup_seq is None or log.first("lost worker"), 90)
                compiled_s = time.monotonic() - configured_at
                ev.set_frame(3, sq.read_silhouettes(3))
                got = ev.evaluate(poses)
                answered = ev.last_cameras_answered
            finally:
                ev.say_goodbye()
                if late is not None:
                    try:
                        late.wait(30)
                    except subprocess.TimeoutExpired:
                        late.kill()
                        late.wait()
    assert not log.first("lost worker"), [line for _, line in log if "lost" in line]
    assert compiled_s > 2 * s.deadline_s, compiled_s  # it did work that long without answering a PING
    assert answered.all() and cold.served > 0
    np.testing.assert_array_equal(got, expected)


def test_a_busy_worker_that_beats_is_kept_and_a_stopped_one_lost(seq):
    """Requests that take far longer than the deadline: the first one of each
    worker (its warm-up) with a fixed 0.3 s --deadline, then, the --deadline
    raised to 30 s, one after the worker's own deadline has adapted to 0.3 s.
    Each worker beats while it works, so neither is lost, as a compile or a
    loaded machine must not lose a worker; then cam_1's worker is SIGSTOPped in
    such a request: late and silent, it is lost within 1.4 s and cam_1 is served
    by the other one."""
    import threading

    from coordinator.service.remote import ADAPTIVE_AFTER

    sq, cams, shape, poses = _rig(seq)
    ref = LocalEvaluator(shape, cams, threads=1)
    ref.set_frame(3, sq.read_silhouettes(3))
    expected = ref.evaluate(poses)
    # a heartbeat timeout of 0.5 s (a PING every 0.125 s), and a request of about
    # 1.5 s a camera on this machine, whatever its speed or load: three times that
    # timeout, timed here on the reference's own kernel (a request holds at most
    # 65,536 poses: an idle machine draws 1.6 s out of no fewer than some 77,000);
    # twice was not enough when the load fell between the timing and a request
    # (0.48 s seen, a machine twice as fast as when timed)
    s = RemoteSettings(deadline_s=0.3, adaptive_min_s=0.3, adaptive_factor=3.0, heartbeat_s=0.125,
                       heartbeat_timeout_s=0.5)
    trial = np.repeat(poses, 100, axis=0)
    t0 = time.perf_counter()
    ref.evaluate(trial)
    per_pose_camera = (time.perf_counter() - t0) / (len(trial) * len(cams))
    copies = min(int(np.ceil(3 * s.heartbeat_timeout_s / per_pose_camera / len(poses))), (1 << 16) // len(poses) - 1)
    big = np.concatenate([poses, np.repeat(poses, copies, axis=0)])
    log = TimedLog()
    with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=s, log=log) as ev:
        with LocalWorkers(2, ev.endpoint, "cpu", log=log, grace_s=3) as lw:
            stopped = []
            try:
                ev.wait_for_workers(2)
                assert all(w.beats for w in ev.workers)
                ev.set_frame(3, sq.read_silhouettes(3))
                t0 = time.monotonic()
                first = ev.evaluate(big)
                first_s = time.monotonic() - t0
                s.deadline_s = 30.0  # now only the adaptive deadline is short
                for _ in range(ADAPTIVE_AFTER):
                    ev.evaluate(poses)
                adapted = max(w.deadline_s for w in ev.workers)
                t0 = time.monotonic()
                later = ev.evaluate(big)
                later_s = time.monotonic() - t0
                assert not log.first("lost worker"), [line for _, line in log if "lost" in line]
                victim = next(w for w in ev.workers if w.cameras == (1,))
                proc = lw.procs[int(victim.name.rsplit("-", 1)[1])]

                def stop():
                    stopped.append(time.monotonic())
                    os.kill(proc.pid, signal.SIGSTOP)

                timer = threading.Timer(0.3, stop)
                timer.start()
                last = ev.evaluate(big)
                timer.join()
                lost = log.first("lost worker", victim.name)
                answered = ev.last_cameras_answered
            finally:
                if stopped:
                    os.kill(proc.pid, signal.SIGCONT)
                ev.say_goodbye()
    # longer than the heartbeat timeout: their beats, not their pace, kept them
    assert min(first_s, later_s) > s.heartbeat_timeout_s and adapted < later_s / 2, (first_s, later_s, adapted)
    assert log.first("is past its", "s deadline, but the worker beats")
    assert lost is not None and "nothing came from it for" in lost[1], lost
    # silent for twice the heartbeat timeout (1 s), and 0.4 s for busy cores' scheduling
    assert lost[0] - stopped[0] <= 2 * s.heartbeat_timeout_s + 0.4, (lost[0] - stopped[0], lost[1])
    assert log.first("takes over cameras ['cam_1']") and answered.all()
    for got in (first, later, last):
        np.testing.assert_array_equal(got[:, :len(poses)], expected)


def test_a_flooding_peer_is_cut_off_and_tracking_goes_on_as_without_it(seq, tmp_path):
    """A peer on the loopback (let in without keys) floods the coordinator with
    PINGs while it tracks: the messages beyond the peer's budget are dropped
    unread, the peer is cut off (its connection closed) and reported, no worker
    is lost, the tracks equal those of the same run without it and the run takes
    about as long. Without the budget the flood (1.8 million log lines in 40 s
    here) kept the coordinator from its workers, which were lost."""

    from common.tracks import load_tracks
    from coordinator.track import TrackSettings, run_track
    from service_helpers import TRACK, start_flooder

    cams = load_calibration(Sequence.open(seq).calibration_path)
    shape = HandShape.load(seq / "hand.toml")
    log = TimedLog()
    times = {}
    with RemoteEvaluator("tcp://127.0.0.1:*", shape, cams, settings=RemoteSettings(), log=log) as ev:
        with LocalWorkers(2, ev.endpoint, "cpu", log=log, grace_s=3):
            flooder = None
            try:
                ev.wait_for_workers(2)
                run_track(seq, tmp_path / "warm.npz", TrackSettings(max_frames=2, **TRACK), evaluator=ev,
                          progress=False, log=log)  # the kernels' first launches, untimed
                for run in ("quiet", "flooded"):
                    if run == "flooded":
                        flooder = start_flooder(ev.endpoint)
                    t0 = time.monotonic()
                    run_track(seq, tmp_path / f"{run}.npz", TrackSettings(**TRACK), evaluator=ev, progress=False,
                              log=log)
                    times[run] = time.monotonic() - t0
                still_flooding = flooder.poll() is None
                stats = ev.stats_line()
            finally:
                if flooder is not None:
                    flooder.kill()
                    flooder.wait()
                ev.say_goodbye()
    quiet, flooded = load_tracks(tmp_path / "quiet.npz"), load_tracks(tmp_path / "flooded.npz")
    assert still_flooding
    assert log.first("cut off peer", "(--peer-rate) dropped", "its connection closed"), [line for _, line in log]
    assert ev.peers_cut >= 1 and ev.flood_dropped >= RemoteSettings().peer_rate, stats
    assert "flooding peers dropped" in stats
    assert sum("ignored: not a registered worker" in line for _, line in log) <= 20
    assert not log.first("lost worker"), [line for _, line in log if "lost" in line]
    np.testing.assert_array_equal(flooded.poses, quiet.poses)
    np.testing.assert_array_equal(flooded.cameras_used, quiet.cameras_used)
    assert flooded.complete and flooded.cameras_used.all()
    assert times["flooded"] <= 2 * times["quiet"] + 1.0, times


def _fault_runs():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "deploy" / "local" / "fault_runs.py"
    spec = importlib.util.spec_from_file_location("fault_runs", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_kill_fault_run_at_a_small_size(tmp_path):
    """deploy/local/fault_runs.py --runs kill, scaled down: every kill is seen at
    once, no frame goes without a camera, the poses are the fault-free run's."""
    import json

    out = tmp_path / "faults.json"
    status = _fault_runs().main(["--runs", "kill", "--frames", "24", "--events", "2", "--period", "1.5",
                                 "--workers", "3", "--cameras", "2", "--size", "48", "--work", str(tmp_path),
                                 "--json", str(out)])
    kill = json.loads(out.read_text())["kill"]
    assert status == 0, kill["checks"]
    assert kill["events"] == 2 and kill["frames_finished"] == 24 and kill["camera_frames_missing"] == 0
    assert kill["loss_after_s_max"] < 0.5 and kill["poses_equal_where_no_camera_missing"]
    assert all("connection closed" in e["loss_reason"] for e in kill["per_event"])


@pytest.mark.slow
def test_every_fault_run_at_a_small_size(tmp_path):
    """All three runs, scaled down (the faster tests above, test_distributed's
    stopped worker and test_resume's killed coordinator cover what they check)."""
    import json

    out = tmp_path / "faults.json"
    status = _fault_runs().main(["--frames", "60", "--events", "2", "--period", "2", "--workers", "3",
                                 "--cameras", "2", "--size", "48", "--stop-s", "3", "--stop-after", "2",
                                 "--stop-tail", "1", "--work", str(tmp_path), "--json", str(out)])
    summary = json.loads(out.read_text())
    assert status == 0, {r: summary[r]["checks"] for r in ("kill", "stop", "coordinator")}
    assert summary["stop"]["detection_s"] <= 2.0 and summary["coordinator"]["every_frame_once"]


def test_a_worker_busy_longer_than_its_timeout_stays_while_the_coordinator_talks(seq):
    """A request that keeps a worker busy longer than its --timeout (here 1 s; a
    cold kernel compile can outlast the default 60 s) while the coordinator
    goes on PINGing it: the PINGs wait in its socket, so it must not take the
    coordinator for gone once it is done, but answer them and stay; meanwhile
    it beats (PONGs of seq 0), at most every 50 ms however short the period."""
    from common.protocol import Configure, Eval, Frame, Ping, Pong, Result, encode
    from common.render import ChamferSettings
    from service_helpers import RawWorker

    sq, cams, shape, poses = _rig(seq)
    busy = np.repeat(poses, 40000 // len(poses), axis=0)
    with RawWorker(timeout_s=1, threads=1) as w:
        w.register()
        started = time.monotonic()
        w.send(*encode(Configure(w.session, "w0", shape, [c.name for c in cams], (0, 1), cams, cams[0].size,
                                 ChamferSettings(), (0, 1), 0.001, beats=True), w.session))
        w.send(*encode(Frame(3, (0, 1), sq.read_silhouettes(3)), w.session))
        w.send(*encode(Eval(1, 3, (0, 1), 0, busy), w.session))
        result, pongs, seq_no, beats = None, set(), 0, 0
        end = time.monotonic() + 90
        while result is None:
            assert time.monotonic() < end, "no RESULT"
            seq_no += 1
            w.send(*encode(Ping(seq_no), w.session))
            if w.router.poll(200):
                msg = w.recv()
                if isinstance(msg, Result):
                    result = msg
                elif isinstance(msg, Pong) and msg.seq == 0:
                    beats += 1
                elif isinstance(msg, Pong):
                    pongs.add(msg.seq)
        assert result.seconds > 1.0, f"the request took {result.seconds:.2f} s: too quick to test the timeout"
        # (the CONFIGURE's kernel loads beat too)
        assert 1 <= beats <= (time.monotonic() - started) / 0.045 + 1, (beats, time.monotonic() - started)
        while len(pongs) < seq_no:
            msg = w.recv(5000)
            assert isinstance(msg, Pong) and msg.seq, msg
            pongs.add(msg.seq)
        w.send(*encode(Ping(seq_no + 1), w.session))
        assert w.recv(5000).seq == seq_no + 1
        assert w.proc.poll() is None
    assert "nothing from the coordinator" not in w.log
