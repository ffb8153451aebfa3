"""The render service's fault runs, one command, with real processes on 127.0.0.1
(docs/distributed.md, "Fault runs").

    python deploy/local/fault_runs.py --work /tmp/faults --json faults.json
    python deploy/local/fault_runs.py --runs kill --frames 120 --events 10 --period 1.5   # a short one

Each run tracks a synthetic take made with ``phalanx synth`` (``--cameras``,
``--size``, ``--frames``) with the constrained model and a small particle
count, and compares it with a fault-free in-process run of the same seed
(which a distributed run equals bit for bit):

kill
    ``--workers`` render workers; every ``--period`` seconds one that serves a
    camera is SIGKILLed and a new one started, ``--events`` times.  The frames
    are paced at ``--fps`` (auto: the take spread over the events' time, as a
    camera would deliver them).  Reports the frames finished, the camera-frames
    missing, per event the time to the loss, its reason and the longest run of
    frames finished without some camera, and whether the frames tracked with
    every camera equal the fault-free run's.
stop
    The default liveness settings (``RemoteSettings()``); ``--stop-after``
    seconds into the take a serving worker is SIGSTOPped for ``--stop-s``
    seconds, then continued.  Reports the time to detection, the longest time
    between consecutive frames after the first, the first frame's time (its
    kernel loads; ``--cold-cache``: kernels compiled from nothing) and
    whether any worker was lost before the stop.
coordinator
    ``phalanx coordinator`` with ``--workers`` ``phalanx worker`` processes;
    SIGKILLed once its tracks file holds ``--kill-at`` frames and started again
    with ``--resume`` on the same address.  Reports whether the workers
    registered again by themselves (and how long it took), whether the tracks
    file holds every frame once, and the temporary files left in its folder.

The kill and stop runs run the coordinator (``RemoteEvaluator``) in this
process, so that each frame's start and each log line carry a time; the
workers are always processes of their own.  Exit status 0 when every check
holds, 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# after PYTHONPATH, so that another copy of a package can come first
sys.path.append(str(ROOT))

import numpy as np  # noqa: E402

from common.atomic import TEMP_MARK  # noqa: E402
from common.errors import FormatError  # noqa: E402
from common.tracks import load_tracks  # noqa: E402
from coordinator.service.launch import worker_command  # noqa: E402
from coordinator.service.remote import RemoteEvaluator, RemoteSettings  # noqa: E402

CLI = [sys.executable, "-m", "coordinator.cli"]


def _env() -> dict:
    """The children's environment: this checkout first on their path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


class TimedLog:
    """The coordinator's log: (monotonic time, line), also written to a file."""

    def __init__(self, path: Path):
        self.lines: list[tuple[float, str]] = []
        self._file = open(path, "w", buffering=1)

    def __call__(self, line: str) -> None:
        t = time.monotonic()
        self.lines.append((t, line))
        self._file.write(f"{t:.3f} {line}\n")

    def first(self, *parts: str, after: float = -math.inf) -> tuple[float, str] | None:
        # a copy: the coordinator's thread appends while another thread reads
        return next(((t, line) for t, line in list(self.lines) if t >= after and all(p in line for p in parts)),
                    None)

    def close(self) -> None:
        self._file.close()


class Workers:
    """Worker processes by name, each logging to DIR/NAME.log."""

    def __init__(self, connect: str, folder: Path, env: dict | None = None):
        self.connect, self.folder, self.env = connect, folder, env or _env()
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def start(self, name: str) -> subprocess.Popen:
        self.logs[name] = self.folder / f"{name}.log"
        with open(self.logs[name], "w") as err:
            p = subprocess.Popen(worker_command(self.connect, "cpu", name, timeout_s=60, threads=1),
                                 stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, env=self.env)
        self.procs[name] = p
        return p

    def serving(self) -> list[str]:
        """The live workers that were given cameras (their log says so)."""
        out = []
        for name, p in self.procs.items():
            if p.poll() is None:
                try:
                    if ": cameras [" in self.logs[name].read_text():
                        out.append(name)
                except OSError:
                    pass
        return out

    def stop(self, grace_s: float = 10.0) -> dict[str, int]:
        """Wait ``grace_s`` for them to leave (after the coordinator's BYE), then end them."""
        end = time.monotonic() + grace_s
        for p in self.procs.values():
            try:
                p.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs.values():
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                p.kill()
                p.wait()
        return {name: p.returncode for name, p in self.procs.items()}


class PacedEvaluator(RemoteEvaluator):
    """A ``RemoteEvaluator`` that starts frame i > 0 no earlier than (i - 1) / ``fps``
    after frame 1 (the first frame carries the kernel loads; serving the workers
    meanwhile, as a coordinator waiting for a camera's next frame does) and
    keeps when each frame started."""

    def __init__(self, *args, fps: float = 0.0, **kw):
        super().__init__(*args, **kw)
        self.fps = fps
        self.frame_starts: list[float] = []

    def set_frame(self, frame, images):
        if self.fps > 0 and len(self.frame_starts) >= 2:
            slot = self.frame_starts[1] + (len(self.frame_starts) - 1) / self.fps
            while (left := slot - time.monotonic()) > 0:
                self._pump(min(left, self.settings.heartbeat_s))
        self.frame_starts.append(time.monotonic())
        super().set_frame(frame, images)


# --- the take and the fault-free run ------------------------------------------------

def take(work: Path, a) -> Path:
    """The synthetic take of these options (made once, by ``phalanx synth``)."""
    out = work / f"take-{a.cameras}cam-{a.size}px-{a.frames}f-seed{a.take_seed}"
    if not (out / "sequence.toml").exists():
        subprocess.run([*CLI, "synth", str(out), "--cameras", str(a.cameras), "--size", str(a.size),
                        "--frames", str(a.frames), "--seed", str(a.take_seed)], check=True, env=_env(),
                       stdout=subprocess.DEVNULL)
    return out


def track_settings(a, frames: int | None = None):
    from coordinator.track import TrackSettings

    # the filter alone (refine 0): each frame is `repeat` requests a worker, as the faults are timed by
    return TrackSettings(model="constrained", particles=a.particles, repeat=a.repeat, init="truth", seed=a.seed,
                         max_frames=frames or a.frames, refine=0)


def track_args(a, frames: int | None = None) -> list[str]:
    return ["--model", "constrained", "--particles", str(a.particles), "--repeat", str(a.repeat), "--init",
            "truth", "--seed", str(a.seed), "--max-frames", str(frames or a.frames), "--refine", "0"]


def reference(work: Path, seq: Path, a, frames: int | None = None):
    """The fault-free in-process run of the same seed (made once)."""
    from coordinator.track import run_track

    n = frames or a.frames
    out = work / f"reference-{seq.name}-p{a.particles}-r{a.repeat}-s{a.seed}-{n}f.npz"
    try:
        tracks = load_tracks(out)
        if tracks.complete and len(tracks) == n:
            return tracks
    except (FormatError, OSError):
        pass
    run_track(seq, out, track_settings(a, n), progress=False, log=lambda _m: None)
    return load_tracks(out)


def _rig(seq: Path):
    from common.camera import load_calibration
    from common.sequence import Sequence
    from coordinator.track import load_hand

    with Sequence.open(seq) as sq:
        cams = load_calibration(sq.calibration_path)
    return load_hand(seq, None), cams


def _longest_run(bad: np.ndarray) -> tuple[int, int]:
    """(length, start) of the longest run of True in ``bad``."""
    best, start, run = 0, 0, 0
    for i, b in enumerate(bad):
        run = run + 1 if b else 0
        if run > best:
            best, start = run, i - run + 1
    return best, start


def _compare(tracks, ref) -> dict:
    """Whether the frames tracked with every camera have the fault-free run's poses."""
    full = tracks.cameras_used.all(axis=1)
    n = min(len(tracks), len(ref))
    full_n = full[:n]
    same_frames = bool(np.array_equal(tracks.frames[:n], ref.frames[:n]))
    diff = np.abs(tracks.poses[:n][full_n] - ref.poses[:n][full_n])
    first_missing = int(np.argmin(full)) if not full.all() else None
    return {
        "frames_with_every_camera": int(full.sum()),
        "poses_equal_where_no_camera_missing": same_frames and bool(np.array_equal(
            tracks.poses[:n][full_n], ref.poses[:n][full_n])),
        "max_abs_pose_difference": float(diff.max()) if diff.size else 0.0,
        # after a frame without some camera the filter's state is another's: the
        # frames after it need not equal the fault-free run's
        "first_frame_missing_a_camera": first_missing,
    }


def _gaps(starts: list[float]) -> dict:
    gaps = np.diff(np.asarray(starts))
    after_first = gaps[1:]
    return {
        "first_frame_s": float(gaps[0]) if len(gaps) else None,
        "longest_time_between_frames_s": float(after_first.max()) if len(after_first) else None,
        "median_time_between_frames_s": float(np.median(after_first)) if len(after_first) else None,
    }


def run_folder(work: Path, a, name: str, frames: int | None = None) -> tuple:
    """A run's take (its folder), its fault-free reference tracks (``frames`` of them) and its own folder."""
    seq = take(work, a)
    ref = reference(work, seq, a, frames)
    folder = work / name
    folder.mkdir(parents=True, exist_ok=True)
    return seq, ref, folder


# --- kill: SIGKILL and restart a serving worker every period ------------------------

def run_kill(work: Path, a, log_line=print) -> dict:
    from coordinator.track import run_track

    seq, ref, folder = run_folder(work, a, "kill")
    out = folder / "tracks.npz"
    out.unlink(missing_ok=True)
    fps = a.fps if a.fps is not None else (a.frames - 1) / (a.events * a.period + a.period)
    settings = track_settings(a)
    shape, cams = _rig(seq)
    log = TimedLog(folder / "coordinator.log")
    rng = np.random.default_rng(a.seed)
    events: list[dict] = []
    done = threading.Event()
    counter = [a.workers]

    def kill_loop(ev: PacedEvaluator, pool: Workers) -> None:
        # the period counts from the end of the first frame (its kernel loads)
        while len(ev.frame_starts) < 2 and not done.wait(0.01):
            pass
        if done.is_set():
            return
        t0 = ev.frame_starts[1]
        for k in range(a.events):
            if done.wait(max(0.0, t0 + (k + 1) * a.period - time.monotonic())):
                return
            serving = pool.serving()
            if not serving:
                continue
            victim = serving[int(rng.integers(len(serving)))]
            p = pool.procs[victim]
            t = time.monotonic()
            os.kill(p.pid, signal.SIGKILL)
            p.wait()
            name = f"w{counter[0]}"
            counter[0] += 1
            pool.start(name)
            events.append({"t": t, "killed": victim, "started": name, "frame_index": len(ev.frame_starts) - 1})

    with PacedEvaluator("tcp://127.0.0.1:*", shape, cams, settings.chamfer_settings(), RemoteSettings(),
                        log=log, fps=fps) as ev:
        pool = Workers(ev.endpoint, folder)
        killer = threading.Thread(target=kill_loop, args=(ev, pool), daemon=True)
        try:
            for i in range(a.workers):
                pool.start(f"w{i}")
            ev.wait_for_workers(a.workers)
            killer.start()
            log_line(f"kill: {a.frames} frames at {fps:.3g} frames/s, {a.workers} workers, a serving worker "
                     f"SIGKILLed and restarted every {a.period:g} s, {a.events} times")
            run_track(seq, out, settings, evaluator=ev, progress=False, log=log)
        finally:
            done.set()
            if killer.is_alive():
                killer.join(30)
            ev.say_goodbye()
        exits = pool.stop()
    log.close()
    tracks = load_tracks(out)
    bad = ~tracks.cameras_used.all(axis=1)
    starts = ev.frame_starts
    per_event = []
    for i, e in enumerate(events):
        lo = e["frame_index"]
        hi = events[i + 1]["frame_index"] if i + 1 < len(events) else len(tracks)
        run, at = _longest_run(bad[lo:hi])
        lost = log.first("lost worker", f"{e['killed']} (", after=e["t"])
        joined = log.first(f"worker {e['started']} (", "serves cameras", after=e["t"])
        run_s = 0.0
        if run:
            end = lo + at + run
            run_s = (starts[end] if end < len(starts) else starts[-1]) - starts[lo + at]
        per_event.append({
            "killed": e["killed"], "frame": int(tracks.frames[lo]) if lo < len(tracks) else None,
            "loss_after_s": None if lost is None else round(lost[0] - e["t"], 4),
            "loss_reason": None if lost is None else lost[1].split(": ", 2)[-1],
            "replacement_serving_after_s": None if joined is None else round(joined[0] - e["t"], 3),
            "longest_run_without_some_camera_frames": run, "longest_run_without_some_camera_s": round(run_s, 3),
        })
    detections = [e["loss_after_s"] for e in per_event if e["loss_after_s"] is not None]
    worst_run = max(per_event, key=lambda e: e["longest_run_without_some_camera_s"], default=None)
    result = {
        "frames": a.frames, "fps": fps, "workers": a.workers, "cameras": a.cameras, "period_s": a.period,
        "events_asked": a.events, "events": len(events),
        "frames_finished": len(tracks), "complete": bool(tracks.complete),
        "camera_frames_missing": int((~tracks.cameras_used).sum()),
        "frames_missing_a_camera": int(bad.sum()),
        "longest_run_without_some_camera_frames": max((e["longest_run_without_some_camera_frames"]
                                                       for e in per_event), default=0),
        "longest_run_without_some_camera_s": worst_run["longest_run_without_some_camera_s"] if worst_run else 0.0,
        "losses_detected": len(detections),
        "loss_after_s_median": float(np.median(detections)) if detections else None,
        "loss_after_s_max": max(detections) if detections else None,
        "loss_reasons": sorted({e["loss_reason"] for e in per_event if e["loss_reason"]}),
        "workers_lost_not_killed": sorted({line.split("lost worker ", 1)[1].split(" (")[0]
                                           for _, line in log.lines if "lost worker" in line}
                                          - {e["killed"] for e in events}),
        **_gaps(starts), **_compare(tracks, ref),
        "worker_exit_codes": sorted(set(exits.values()), key=str),
        "per_event": per_event,
    }
    result["checks"] = {
        "every_frame_finished": result["frames_finished"] == a.frames and result["complete"],
        "every_event_ran": len(events) == a.events,
        "every_loss_detected": len(detections) == len(events),
        "run_without_some_camera_at_most_1_s": result["longest_run_without_some_camera_s"] <= 1.0,
        "poses_equal_where_no_camera_missing": result["poses_equal_where_no_camera_missing"],
    }
    return result


# --- stop: SIGSTOP a serving worker with the default liveness settings --------------

def run_stop(work: Path, a, log_line=print) -> dict:
    from coordinator.track import run_track

    # the first frame, then the frames of the time before the stop, the stop and after it
    frames = min(a.frames, int(math.ceil((a.stop_after + a.stop_s + a.stop_tail) * a.stop_fps)) + 1)
    seq, ref, folder = run_folder(work, a, "stop", frames)
    out = folder / "tracks.npz"
    out.unlink(missing_ok=True)
    settings = track_settings(a, frames)
    shape, cams = _rig(seq)
    log = TimedLog(folder / "coordinator.log")
    env = _env()
    if a.cold_cache:
        cache = folder / "warp-cache"
        if cache.exists():
            import shutil

            shutil.rmtree(cache)
        env["WARP_CACHE_PATH"] = str(cache)
    done = threading.Event()
    stop: dict = {}

    def stop_loop(ev: PacedEvaluator, pool: Workers) -> None:
        while len(ev.frame_starts) < 2 and not done.wait(0.01):
            pass
        if done.is_set() or done.wait(max(0.0, ev.frame_starts[1] + a.stop_after - time.monotonic())):
            return
        serving = pool.serving()
        if not serving:
            return
        victim = serving[-1]
        p = pool.procs[victim]
        stop.update(victim=victim, t=time.monotonic(), frame_index=len(ev.frame_starts) - 1)
        os.kill(p.pid, signal.SIGSTOP)
        done.wait(a.stop_s)
        stop["continued"] = time.monotonic()
        os.kill(p.pid, signal.SIGCONT)

    remote = RemoteSettings() if a.deadline is None else RemoteSettings(deadline_s=a.deadline)
    with PacedEvaluator("tcp://127.0.0.1:*", shape, cams, settings.chamfer_settings(), remote, log=log,
                        fps=a.stop_fps) as ev:
        pool = Workers(ev.endpoint, folder, env)
        stopper = threading.Thread(target=stop_loop, args=(ev, pool), daemon=True)
        try:
            for i in range(a.workers):
                pool.start(f"w{i}")
            ev.wait_for_workers(a.workers)
            stopper.start()
            log_line(f"stop: {frames} frames at {a.stop_fps:g} frames/s, {a.workers} workers, "
                     f"{'defaults' if a.deadline is None else '--deadline ' + format(a.deadline, 'g')} "
                     f"(heartbeat {remote.heartbeat_s:g} s, timeout {remote.heartbeat_timeout_s:g} s, deadline "
                     f"{remote.deadline_s:g} s then adaptive); a serving worker SIGSTOPped {a.stop_after:g} s "
                     f"into the take for {a.stop_s:g} s{', kernels compiled from nothing' if a.cold_cache else ''}")
            run_track(seq, out, settings, evaluator=ev, progress=False, log=log)
        finally:
            done.set()
            if stopper.is_alive():
                stopper.join(30)
            if "continued" not in stop and "victim" in stop:
                os.kill(pool.procs[stop["victim"]].pid, signal.SIGCONT)
            ev.say_goodbye()
        pool.stop()
    log.close()
    tracks = load_tracks(out)
    result = {"frames": frames, "fps": a.stop_fps, "workers": a.workers, "stop_s": a.stop_s,
              "cold_cache": bool(a.cold_cache), "deadline_s": remote.deadline_s,
              "frames_finished": len(tracks), "complete": bool(tracks.complete),
              "camera_frames_missing": int((~tracks.cameras_used).sum()), **_gaps(ev.frame_starts),
              **_compare(tracks, ref)}
    if stop:
        lost = log.first("lost worker", f"{stop['victim']} (", after=stop["t"])
        back = log.first(f"worker {stop['victim']} (", "registered", after=stop.get("continued", math.inf))
        early = [line for t, line in log.lines if "lost worker" in line and t < stop["t"]]
        result.update({
            "stopped": stop["victim"], "stopped_at_frame": int(tracks.frames[stop["frame_index"]]),
            "detection_s": None if lost is None else round(lost[0] - stop["t"], 3),
            "detection_reason": None if lost is None else lost[1].split(": ", 2)[-1],
            "registered_again_after_continue_s": None if back is None else round(back[0] - stop["continued"], 3),
            "losses_before_the_stop": early,
        })
    result["checks"] = {
        "stopped": bool(stop),
        "detected_within_2_s": result.get("detection_s") is not None and result["detection_s"] <= 2.0,
        "no_loss_before_the_stop": bool(stop) and not result["losses_before_the_stop"],
        "every_frame_finished": result["frames_finished"] == frames and result["complete"],
        "no_camera_missing": result["camera_frames_missing"] == 0,
    }
    return result


# --- coordinator: SIGKILL it at frame K, start it again with --resume ---------------

class _Lines(threading.Thread):
    """A child's stderr, line by line with the time each came, also into a file."""

    def __init__(self, stream, path: Path):
        super().__init__(daemon=True)
        self.stream, self.path, self.lines = stream, path, []

    def run(self) -> None:
        with open(self.path, "w") as f:
            for line in self.stream:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                f.write(line)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_coordinator(work: Path, a, log_line=print) -> dict:
    seq, ref, folder = run_folder(work, a, "coordinator")
    tracks_dir = folder / "out"
    if tracks_dir.exists():
        import shutil

        shutil.rmtree(tracks_dir)
    tracks_dir.mkdir()
    out = tracks_dir / "tracks.npz"
    address = f"tcp://127.0.0.1:{_free_port()}"
    cmd = [*CLI, "coordinator", str(seq), "--listen", address, "--expect-workers", str(a.workers), "--out",
           str(out), *track_args(a)]
    env = _env()
    pool = Workers(address, folder, env)
    log_line(f"coordinator: {a.frames} frames, {a.workers} workers; `phalanx coordinator` SIGKILLed at frame "
             f"{a.kill_at}, then started again with --resume on {address}")
    first = second = None
    result: dict = {"frames": a.frames, "workers": a.workers, "kill_at": a.kill_at}
    try:
        with open(folder / "first.log", "w") as err:
            first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
        for i in range(a.workers):
            pool.start(f"c{i}")
        end = time.monotonic() + a.timeout
        while True:
            if first.poll() is not None:
                raise RuntimeError(f"the first coordinator exited ({first.returncode}) before frame {a.kill_at}; "
                                   f"see {folder / 'first.log'}")
            if time.monotonic() > end:
                raise RuntimeError(f"the first coordinator did not reach frame {a.kill_at} in {a.timeout:g} s")
            try:
                if len(load_tracks(out)) >= a.kill_at:
                    break
            except (FormatError, OSError):
                pass
            time.sleep(0.02)
        os.kill(first.pid, signal.SIGKILL)
        first.wait()
        killed = load_tracks(out)
        result["frames_on_disk_at_the_kill"] = len(killed)
        result["temp_files_after_the_kill"] = sorted(p.name for p in tracks_dir.iterdir() if TEMP_MARK in p.name)
        started = time.monotonic()
        with open(folder / "second.out", "w") as so:
            second = subprocess.Popen([*cmd, "--resume"], stdout=so, stderr=subprocess.PIPE, text=True, env=env)
        lines = _Lines(second.stderr, folder / "second.log")
        lines.start()
        second.wait(a.timeout)
        lines.join(10)
        stdout = (folder / "second.out").read_text()
        result["second_exit_code"] = second.returncode
        registered = next((t for t, line in lines.lines if f"{a.workers} workers registered" in line), None)
        bound = next((t for t, line in lines.lines if "listening on" in line), None)
        # from the restart (the new process's start-up included), and from its bind
        result["workers_registered_again_after_s"] = None if registered is None else round(registered - started, 3)
        result["workers_registered_again_after_bind_s"] = None if None in (registered, bound) else \
            round(registered - bound, 3)
        result["summary_line"] = stdout.strip().splitlines()[-1] if stdout.strip() else ""
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        exits = pool.stop(30)
    done = load_tracks(out)
    rejoined = []
    for name, path in pool.logs.items():
        text = path.read_text()
        if "went away; registering again" in text and text.count("session ") >= 2:
            rejoined.append(name)
    n_killed = result.get("frames_on_disk_at_the_kill", 0)
    result.update({
        "workers_rejoined_by_themselves": len(rejoined), "worker_exit_codes": exits,
        "frames_finished": len(done), "complete": bool(done.complete),
        "every_frame_once": bool(np.array_equal(np.sort(done.frames), ref.frames))
                            and len(set(done.frames.tolist())) == len(done),
        "frames_in_order": bool(np.array_equal(done.frames, ref.frames)),
        "frames_before_the_kill_unchanged": bool(np.array_equal(done.poses[:n_killed], killed.poses)),
        "frames_before_the_kill_equal_fault_free": bool(np.array_equal(killed.poses, ref.poses[:n_killed])),
        "temp_files_left": sorted(p.name for p in tracks_dir.iterdir() if TEMP_MARK in p.name),
    })
    result["checks"] = {
        "killed_mid_run": 0 < n_killed < a.frames,
        "resumed_run_succeeded": result.get("second_exit_code") == 0,
        "workers_rejoined_by_themselves": len(rejoined) == a.workers,
        "every_frame_once": result["every_frame_once"] and result["complete"],
        "no_temp_files_left": not result["temp_files_left"],
        "workers_left_on_bye": all(c == 0 for c in exits.values()),
    }
    return result


RUNS = {"kill": run_kill, "stop": run_stop, "coordinator": run_coordinator}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--runs", default="kill,stop,coordinator", help="which runs, comma-separated (%(default)s)")
    p.add_argument("--work", type=Path, default=Path("fault-runs"),
                   help="folder for the take, the fault-free runs, tracks and logs (%(default)s)")
    p.add_argument("--json", type=Path, default=None, help="write the summary here")
    take_ = p.add_argument_group("the take and the tracker")
    take_.add_argument("--frames", type=int, default=1000)
    take_.add_argument("--cameras", type=int, default=5)
    take_.add_argument("--size", type=int, default=64)
    take_.add_argument("--take-seed", type=int, default=7)
    take_.add_argument("--particles", type=int, default=32)
    take_.add_argument("--repeat", type=int, default=2)
    take_.add_argument("--seed", type=int, default=3, help="the tracker's seed (and the choice of victims)")
    take_.add_argument("--workers", type=int, default=5)
    kill = p.add_argument_group("kill")
    kill.add_argument("--events", type=int, default=100)
    kill.add_argument("--period", type=float, default=3.0, help="seconds between kills (%(default)s)")
    kill.add_argument("--fps", type=float, default=None,
                      help="pace the frames (default: the take over the events' time; 0: as fast as it goes)")
    stop = p.add_argument_group("stop")
    stop.add_argument("--stop-s", type=float, default=10.0)
    stop.add_argument("--stop-after", type=float, default=5.0,
                      help="seconds after the first frame (%(default)s)")
    stop.add_argument("--stop-tail", type=float, default=5.0, help="seconds of frames after the continue")
    stop.add_argument("--stop-fps", type=float, default=10.0)
    stop.add_argument("--cold-cache", action="store_true",
                      help="the workers compile their kernels into a fresh Warp kernel cache")
    stop.add_argument("--deadline", type=float, default=None,
                      help="the coordinator's --deadline (default: RemoteSettings' 60 s); with --cold-cache, "
                           "one shorter than the first frame's compiles")
    coord = p.add_argument_group("coordinator")
    coord.add_argument("--kill-at", type=int, default=None, help="frame to kill it at (default: half the frames)")
    coord.add_argument("--timeout", type=float, default=600.0, help="seconds a coordinator may take")
    return p


def main(argv: list[str] | None = None) -> int:
    a = parser().parse_args(argv)
    runs = [r.strip() for r in a.runs.split(",") if r.strip()]
    unknown = [r for r in runs if r not in RUNS]
    if unknown:
        parser().error(f"--runs: unknown {unknown}; choose from {sorted(RUNS)}")
    a.kill_at = a.frames // 2 if a.kill_at is None else a.kill_at
    if a.frames < 10 or a.events < 1 or a.period <= 0 or not 0 < a.kill_at < a.frames:
        parser().error("expected --frames >= 10, --events >= 1, --period > 0 and 0 < --kill-at < --frames")
    a.work.mkdir(parents=True, exist_ok=True)
    from common.warp_setup import configure_warp
    from coordinator.bench.env import cpu_model

    configure_warp()  # the fault-free runs in this process: no banner

    summary = {"command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
               "cpu_model": cpu_model(), "cpu_count": os.cpu_count(), "load_average_before": list(os.getloadavg())}
    for r in runs:
        t0 = time.monotonic()
        summary[r] = RUNS[r](a.work, a)
        summary[r]["wall_s"] = round(time.monotonic() - t0, 1)
        print(json.dumps({k: v for k, v in summary[r].items() if k != "per_event"}, indent=1), flush=True)
    summary["load_average_after"] = list(os.getloadavg())
    summary["ok"] = all(all(summary[r]["checks"].values()) for r in runs)
    if a.json:
        a.json.write_text(json.dumps(summary, indent=1) + "\n")
        print(f"wrote {a.json}")
    print("every check holds" if summary["ok"] else
          "failed: " + ", ".join(f"{r}.{k}" for r in runs for k, v in summary[r]["checks"].items() if not v))
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
