"""The service under faults, with real worker processes on 127.0.0.1: a dead
worker's connection loses it at once (the socket monitor)."""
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
