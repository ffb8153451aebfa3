"""``phalanx live`` and ``phalanx replay``: tracking from live cameras, poses out as they come (docs/live.md)."""
from __future__ import annotations

import signal
import sys
from contextlib import ExitStack, contextmanager

import click

from coordinator.cli.base import echo_err, friendly
from coordinator.cli.options import kernel_overrides
from coordinator.cli.track import (NEEDS_MOTION_MODEL, _filter_options, _remote_options, _remote_settings,
                                   _worker_options, check_worker_options)


@contextmanager
def _terminate_as_interrupt():
    """SIGTERM (a service manager, a test) ends the run as Ctrl-C does: every file left valid."""
    def handler(_signum, _frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@click.command()
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--publish", required=True,
              help="Bind address of the camera-frame messages (docs/live.md), e.g. tcp://127.0.0.1:5560.")
@click.option("--fps", type=click.FloatRange(0), default=None,
              help="Frames a second (default: the sequence's; 0: as fast as they are read).")
@click.option("--drop", type=click.FloatRange(0, 1, max_open=True), default=0.0, show_default=True,
              help="Share of camera-frames left out at random, as a lossy link would.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed of the drops.")
@click.option("--cameras", default=None, help="Comma-separated subset of the cameras to play (default: all).")
@click.option("--start-at", type=float, default=None,
              help="When the sequence's first frame is due, in seconds since the epoch: replays of one take "
                   "given the same time share one clock (a frame whose time has passed is skipped).")
@click.option("--wait-subscriber", "wait_s", type=click.FloatRange(0), default=30.0, show_default=True,
              help="Seconds to wait for a first subscriber before the clock starts (0: start at once).")
@friendly
def replay(seq, publish, fps, drop, seed, cameras, start_at, wait_s):
    """Play the sequence SEQ as a live source: its frames on --publish in real time."""
    from coordinator.live.replay import run_replay

    names = [c.strip() for c in cameras.split(",") if c.strip()] if cameras else None
    with _terminate_as_interrupt():
        summary = run_replay(seq, publish, fps, drop, seed, names, start_at, wait_s, log=echo_err)
    click.echo(summary.line())
    if summary.interrupted:
        sys.exit(130)


@click.command()
@click.option("--source", "sources", multiple=True, required=True,
              help="Where frames come from (repeatable): a sequence directory (played at --fps), ZeroMQ "
                   "addresses of camera-frame publishers (tcp://host:port, e.g. `phalanx replay`), or "
                   "CAMERA=DEVICE|FILE|URL for OpenCV captures named by the calibration's cameras.")
@click.option("--publish", required=True, help="Bind address of the poses' PUB socket, e.g. tcp://*:5570.")
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="Also append every pose to this tracks file (valid after any interruption).")
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False), default=None,
              help="The rig's calibration.toml (default: a sequence source's own); needed for other sources.")
@click.option("--fps", type=click.FloatRange(0), default=None,
              help="A sequence source's frames a second (default: the sequence's).")
@click.option("--group-by", type=click.Choice(["frame", "time"]), default="frame", show_default=True,
              help="Group the cameras' frames by frame number, or by capture time within --tolerance-ms "
                   "(captures whose frame numbers are their own).")
@click.option("--tolerance-ms", type=click.FloatRange(0), default=10.0, show_default=True,
              help="With --group-by time: capture times this close are one frame.")
@click.option("--wait-ms", type=click.FloatRange(0, min_open=True), default=100.0, show_default=True,
              help="How long a frame waits for a camera that has not sent it before it is tracked without it "
                   "(a later frame with every camera ends the wait at once).")
@click.option("--max-frames", type=click.IntRange(1), default=None, help="Stop after this many frames.")
@click.option("--idle-timeout", "idle_s", type=click.FloatRange(0, min_open=True), default=None,
              help="Stop when no camera-frame has come for this many seconds (default: run until the sources "
                   "end or Ctrl-C).")
@click.option("--wait-subscribers", type=click.IntRange(0), default=0, show_default=True,
              help="Wait for this many pose subscribers before taking frames.")
@click.option("--video-kind", type=click.Choice(["rgb", "silhouette"]), default="rgb", show_default=True,
              help="What CAMERA=... captures show: colour frames (segmented with --segmenter) or silhouettes.")
@_filter_options
@_worker_options
@_remote_options
@friendly(warp=True)
def live(sources, publish, out, calibration, fps, group_by, tolerance_ms, wait_ms, max_frames, idle_s,
         wait_subscribers, video_kind, workers, gpus, listen, expect_workers, auth_dir, insecure, **kw):
    """Track the hand from live cameras and publish each pose as it is computed."""
    from coordinator.live.session import LiveOptions, open_source, run_live
    from coordinator.track import TrackSettings

    remote = _remote_settings(kw)
    check_worker_options(workers, listen, expect_workers)
    if workers or listen:
        from coordinator.service.launch import check_service

        check_service(workers, listen, expect_workers, auth_dir, insecure)  # before any camera is opened
    cams = kw.pop("cameras")
    names = [c.strip() for c in cams.split(",") if c.strip()] if cams else None
    if kw["model"] == "motion" and not kw["motion_model"]:
        raise click.UsageError(NEEDS_MOTION_MODEL)
    kw["kernel"] = kernel_overrides(kw["kernel"], kw["device"])
    settings = TrackSettings(cameras=names, **kw)
    options = LiveOptions(publish, out, group_by, tolerance_ms / 1e3, wait_ms / 1e3, max_frames, idle_s,
                          wait_subscribers)
    source, cameras, shape, pose0 = open_source(list(sources), settings, calibration, fps, video_kind, echo_err)
    with ExitStack() as stack:
        evaluator = None
        if workers or listen:
            from coordinator.service.launch import render_service

            evaluator = render_service(stack, shape, cameras, settings, workers=workers, listen=listen,
                                       expect_workers=expect_workers, auth_dir=auth_dir, remote=remote,
                                       log=echo_err, insecure=insecure, gpus=gpus)
        # Ctrl-C and SIGTERM finish the frame at hand, then stop (run_live)
        summary = run_live(source, cameras, shape, pose0, settings, options, evaluator=evaluator, log=echo_err)
    click.echo(summary.line())
    if summary.interrupted:
        sys.exit(130)


@click.command()
@click.argument("address")
@click.option("--interval", "interval_s", type=click.FloatRange(0, min_open=True), default=1.0, show_default=True,
              help="Seconds between status lines.")
@click.option("--count", type=click.IntRange(1), default=None, help="Stop after this many poses.")
@click.option("--timeout", "timeout_s", type=click.FloatRange(0, min_open=True), default=None,
              help="Stop after this many seconds without a message (default: wait for the end message).")
@click.option("--rerun", "to_rerun", is_flag=True,
              help="Also log every pose into rerun (keypoints, bones, pose, ESS, chamfer per camera, latency): "
                   "a viewer started now, unless --save or --connect says where. Needs `pip install "
                   "'phalanx[viewer]'`.")
@click.option("--save", type=click.Path(dir_okay=False), default=None,
              help="With --rerun: write the recording to this .rrd file as the poses come (readable after "
                   "any interruption; complete once the watch ends).")
@click.option("--spawn", is_flag=True, help="With --rerun and --save or --connect: start a viewer too.")
@click.option("--connect", default=None,
              help="With --rerun: stream to a rerun viewer already running at this gRPC URL, e.g. "
                   "rerun+http://127.0.0.1:9876/relay.")
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False), default=None,
              help="With --rerun: the rig's calibration.toml, to show its cameras.")
@friendly
def watch(address, interval_s, count, timeout_s, to_rerun, save, spawn, connect, calibration):
    """Show a live session's rate, latency and losses from its pose socket ADDRESS (and, with --rerun, its hand)."""
    from coordinator.live.watch import watch as run_watch

    if not to_rerun:
        for name, value in (("--save", save), ("--spawn", spawn), ("--connect", connect),
                            ("--calibration", calibration)):
            if value:
                raise click.UsageError(f"{name} needs --rerun")
        run_watch(address, interval_s, count, timeout_s, echo=click.echo)
        return
    from common.camera import load_calibration
    from coordinator.evaluation.viewer import LiveLogger, close_recording, open_recording, require_rerun

    require_rerun()  # before the calibration is read: a missing extra is the first thing to fix
    cameras = load_calibration(calibration) if calibration else None
    rec = open_recording(f"watch {address}", save, spawn or not (save or connect), connect)
    try:
        # SIGTERM ends the watch as Ctrl-C does, so that the .rrd gets its footer
        with _terminate_as_interrupt():
            run_watch(address, interval_s, count, timeout_s, echo=click.echo, on_message=LiveLogger(rec, cameras))
    finally:
        close_recording(rec)
    if save:
        click.echo(f"recording -> {save}")
