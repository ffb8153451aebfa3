"""``phalanx track --resume``: a killed run goes on from its last frame, every frame once."""
from __future__ import annotations

import os
import shutil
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
from export_tools import interrupted_copy
from service_helpers import free_port, sigint_default

ARGS = ["--model", "constrained", "--particles", "64", "--repeat", "3", "--init", "truth", "--seed", "3"]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "seq"
    synthesize(out, SynthSettings(num_cameras=2, image_size=48, frames=160, seed=4), progress=False)
    return out


def _partial(seq, out, at_least: int, args=ARGS):
    """A real `phalanx track` SIGKILLed once its file holds ``at_least`` frames."""
    proc = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "track", str(seq), "--out", str(out), *args],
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


@pytest.mark.parametrize("sig, code, workers", [(signal.SIGINT, 130, []), (signal.SIGTERM, 143, []),
                                                (signal.SIGTERM, 143, ["--workers", "1"])],
                         ids=["SIGINT", "SIGTERM", "SIGTERM-workers"])
def test_an_interrupted_track_says_what_it_holds_and_how_to_go_on(seq, tmp_path, sig, code, workers):
    """Ctrl-C (SIGINT) or SIGTERM to a real `phalanx track` (in process, or with a
    local worker, which is reaped): the file valid, holding every frame tracked,
    one line saying so on stderr, exit 130 or 143; --resume then goes on."""
    out = tmp_path / "tracks.npz"
    frames = 40  # the signal comes some 5 to 11 frames in (the file is rewritten every 0.5 s)
    args = [*ARGS, "--max-frames", str(frames)]
    proc = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "track", str(seq), "--out", str(out), *args,
                             *workers], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)
    try:
        end = time.monotonic() + 120
        while True:
            assert time.monotonic() < end and proc.poll() is None, "the run never wrote 3 frames"
            try:
                if len(load_tracks(out)) >= 3:
                    break
            except (FormatError, OSError):
                pass
            time.sleep(0.02)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    held = load_tracks(out)
    assert proc.returncode == code, stderr
    assert not held.complete and 3 <= len(held) < frames
    last = stderr.strip().splitlines()[-1]
    assert last == (f"interrupted after frame {int(held.frames[-1])}: {out} holds {len(held)} frames; "
                    f"run the same command with --resume to go on"), stderr
    assert "Aborted" not in stderr and "Traceback" not in stderr and stdout == ""
    if workers:
        import re

        pids = [int(p) for p in re.search(r"\(pids \[([\d, ]+)\]\)", stderr).group(1).split(",")]
        for pid in pids:  # the worker left (or was ended) and was waited for
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *args, "--resume"])
    assert r.exit_code == 0 and f"resuming after frame {int(held.frames[-1])}" in r.output, r.output
    done = load_tracks(out)
    assert done.complete and done.frames.tolist() == list(range(frames))
    np.testing.assert_array_equal(done.poses[:len(held)], held.poses)


def test_a_killed_track_resumes_with_every_frame_once(seq, tmp_path):
    out = tmp_path / "tracks.npz"
    whole = tmp_path / "whole.npz"
    # 48 frames: the file is rewritten every 0.5 s, so the kill comes some 10 frames
    # in, and the run has seconds of frames left when it does
    frames = 48
    args = [*ARGS, "--max-frames", str(frames)]
    run_track(seq, whole, TrackSettings(model="constrained", particles=64, repeat=3, init="truth", seed=3,
                                        max_frames=frames), progress=False, log=lambda _m: None)
    reference = load_tracks(whole)
    killed = _partial(seq, out, 5, args)
    assert not killed.complete and 5 <= len(killed) < len(reference)
    # the frames before the kill are the uninterrupted run's (same seed)
    np.testing.assert_array_equal(killed.poses, reference.poses[:len(killed)])
    # another setting is refused by name and leaves the file as it was
    before = out.read_bytes()
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *args[:3], "32", *args[4:], "--resume"])
    assert r.exit_code != 0 and "particles" in r.output and out.read_bytes() == before
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *args, "--resume"])
    assert r.exit_code == 0, r.output
    assert f"resuming after frame {int(killed.frames[-1])}" in r.output
    done = load_tracks(out)
    assert done.complete
    np.testing.assert_array_equal(done.frames, reference.frames)
    np.testing.assert_array_equal(done.poses[:len(killed)], killed.poses)
    # a complete file is left alone
    before = out.read_bytes()
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *args, "--resume"])
    assert r.exit_code == 0 and out.read_bytes() == before
    assert r.output.strip().splitlines() == [f"{out} is complete ({len(reference)} frames); nothing to do"]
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
    frames = 30  # the kill comes some 5 to 12 frames in (the file is rewritten every 0.5 s)
    coordinator = [sys.executable, "-m", "coordinator.cli", "coordinator", str(seq), "--listen", address,
                   "--expect-workers", "1", "--out", str(out), "--heartbeat", "0.2", "--max-frames", str(frames),
                   *ARGS]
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
    assert done.complete and len(done) == frames and len(set(done.frames.tolist())) == frames
    np.testing.assert_array_equal(done.poses[:len(killed)], killed.poses)
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


# --- the take a tracks file is of ------------------------------------------------------

SHORT = [*ARGS, "--max-frames", "8"]


def _interrupted(whole, out, keep: int):
    """``whole`` as a run interrupted after its first ``keep`` frames leaves it."""
    interrupted_copy(whole, out, keep)
    return load_tracks(out)


@pytest.fixture(scope="module")
def short(seq, tmp_path_factory):
    """A complete 8-frame run of ``seq`` made with SHORT."""
    out = tmp_path_factory.mktemp("short") / "whole.npz"
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(out), *SHORT])
    assert r.exit_code == 0, r.output
    return out


def test_a_tracks_file_records_the_take_it_is_of(seq, short):
    from common.sequence import Sequence

    recorded = load_tracks(short).sequence
    assert recorded == Sequence.open(seq).identity()
    assert recorded["root"] == str(seq.resolve()) and set(recorded["first_images"]) == {"cam_0", "cam_1"}


def test_resume_refuses_a_file_of_another_take(seq, short, tmp_path):
    """The report's case: another take of the rig (another size and seed), the
    same settings; and one whose sequence.toml and calibration are this take's,
    only its images not."""
    other = tmp_path / "r128"
    synthesize(other, SynthSettings(num_cameras=2, image_size=64, frames=60, seed=9), progress=False)
    out = tmp_path / "term_b.npz"
    _interrupted(short, out, 3)
    before = out.read_bytes()
    r = CliRunner().invoke(cli, ["track", str(other), "--out", str(out), *SHORT, "--resume"])
    assert r.exit_code == 1, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and "term_b.npz" in lines[0], r.output
    assert str(seq.resolve()) in lines[0] and "sequence.toml" in lines[0] and "calibration.toml" in lines[0]
    assert "resuming" not in r.output and out.read_bytes() == before
    # identical sequence.toml and calibration.toml, other images
    twin = tmp_path / "twin"
    shutil.copytree(seq, twin)
    (twin / "cam_1" / "000000.png").write_bytes((seq / "cam_1" / "000005.png").read_bytes())
    r = CliRunner().invoke(cli, ["track", str(twin), "--out", str(out), *SHORT, "--resume"])
    assert r.exit_code == 1 and "first frame's images of cam_1" in r.output, r.output
    assert "sequence.toml" not in r.output and out.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_a_moved_take_resumes_and_a_file_without_its_take_resumes_as_before(seq, short, tmp_path):
    moved = tmp_path / "elsewhere" / "take"
    shutil.copytree(seq, moved)
    whole = load_tracks(short)
    out = tmp_path / "moved.npz"
    _interrupted(short, out, 3)
    r = CliRunner().invoke(cli, ["track", str(moved), "--out", str(out), *SHORT, "--resume"])
    assert r.exit_code == 0 and "resuming after frame 2" in r.output, r.output
    done = load_tracks(out)
    assert done.complete and len(done) == len(whole) and done.sequence["root"] == str(moved.resolve())
    # a file written before the take was recorded: resumed as before, and then it records it
    old = tmp_path / "old.npz"
    _interrupted(short, old, 3)
    with np.load(old, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files if k != "sequence_json"}
    with open(old, "wb") as f:
        np.savez(f, **a)
    assert load_tracks(old).sequence is None
    r = CliRunner().invoke(cli, ["track", str(seq), "--out", str(old), *SHORT, "--resume"])
    assert r.exit_code == 0 and "resuming after frame 2" in r.output, r.output
    done = load_tracks(old)
    assert done.complete and len(done) == len(whole) and done.sequence == whole.sequence
