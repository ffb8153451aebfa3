"""``phalanx track --resume``: a killed run goes on from its last frame, every frame once."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from common.errors import FormatError
from common.tracks import load_tracks
from coordinator.cli import main as cli
from coordinator.synthesis.synth import SynthSettings, synthesize
from coordinator.track import TrackSettings, run_track
from service_helpers import free_port

ARGS = ["--model", "constrained", "--particles", "64", "--repeat", "3", "--init", "truth", "--seed", "3"]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "seq"
    synthesize(out, SynthSettings(num_cameras=2, image_size=48, frames=160, seed=4), progress=False)
    return out


def _partial(seq, out, at_least: int):
    """A real `phalanx track` SIGKILLed once its file holds ``at_least`` frames."""
    proc = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "track", str(seq), "--out", str(out), *ARGS],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end:
            assert proc.poll() is None, proc.stderr.read()
            try:
                if len(load_tracks(out)) >= at_least:
                    break
            except (FormatError, OSError):
                pass
            time.sleep(0.05)
        else:
            raise AssertionError("the run never wrote enough frames")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return load_tracks(out)


def test_a_killed_track_resumes_with_every_frame_once(seq, tmp_path):
    out = tmp_path / "tracks.npz"
    whole = tmp_path / "whole.npz"
    run_track(seq, whole, TrackSettings(model="constrained", particles=64, repeat=3, init="truth", seed=3),
              progress=False, log=lambda _m: None)
    reference = load_tracks(whole)
    killed = _partial(seq, out, 5)
    assert not killed.complete and 5 <= len(killed) < len(reference)
    # the frames before the kill are the uninterrupted run's (same seed)
    np.testing.assert_array_equal(killed.poses, reference.poses[:len(killed)])
    # another setting is refused by name and leaves the file as it was
    before = out.read_bytes()
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *ARGS[:3], "32", *ARGS[4:], "--resume"])
    assert r.exit_code != 0 and "particles" in r.output and out.read_bytes() == before
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *ARGS, "--resume"])
    assert r.exit_code == 0, r.output
    assert f"resuming after frame {int(killed.frames[-1])}" in r.output
    done = load_tracks(out)
    assert done.complete
    np.testing.assert_array_equal(done.frames, reference.frames)
    np.testing.assert_array_equal(done.poses[:len(killed)], killed.poses)
    # a complete file is left alone
    before = out.read_bytes()
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *ARGS, "--resume"])
    assert r.exit_code == 0 and "nothing to resume" in r.output and out.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_resume_without_a_file_starts_the_run(seq, tmp_path):
    s = TrackSettings(model="constrained", particles=16, repeat=1, init="truth", seed=1, max_frames=3)
    run_track(seq, tmp_path / "new.npz", s, progress=False, log=lambda _m: None, resume=True)
    assert load_tracks(tmp_path / "new.npz").complete and len(load_tracks(tmp_path / "new.npz")) == 3


def test_a_killed_coordinator_resumes_and_its_worker_rejoins(seq, tmp_path):
    """SIGKILL `phalanx coordinator` mid-run and start it again with --resume on
    the same address: the worker that served it registers again by itself and
    the tracks file ends with every frame once."""
    out = tmp_path / "tracks.npz"
    address = f"tcp://127.0.0.1:{free_port()}"
    coordinator = [sys.executable, "-m", "coordinator.cli", "coordinator", str(seq), "--listen", address,
                   "--expect-workers", "1", "--out", str(out), "--heartbeat", "0.2", "--max-frames", "60", *ARGS]
    worker = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "worker", "--connect", address,
                               "--name", "steady", "--timeout", "60"], stderr=subprocess.PIPE, text=True)
    first = second = None
    try:
        first = subprocess.Popen(coordinator, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        end = time.monotonic() + 120
        while True:
            assert time.monotonic() < end, "the first coordinator never wrote 5 frames"
            assert first.poll() is None and worker.poll() is None
            try:
                if len(load_tracks(out)) >= 5:
                    break
            except (FormatError, OSError):
                pass
            time.sleep(0.05)
        os.kill(first.pid, signal.SIGKILL)
        first.wait(30)
        killed = load_tracks(out)
        assert not killed.complete
        second = subprocess.Popen([*coordinator, "--resume"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
        stdout, stderr = second.communicate(timeout=180)
        assert second.returncode == 0, stderr
        assert "resuming after frame" in stderr
        assert worker.wait(60) == 0  # the second coordinator's goodbye ends it
    finally:
        for p in (first, second, worker):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    log = worker.stderr.read()
    assert "went away; registering again" in log and log.count("session ") >= 2
    done = load_tracks(out)
    assert done.complete and len(done) == 60 and len(set(done.frames.tolist())) == 60
    np.testing.assert_array_equal(done.poses[:len(killed)], killed.poses)
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
