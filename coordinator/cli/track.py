"""``phalanx track``, ``coordinator``, ``worker``, ``keys``, ``evaluate``, ``demo``: tracking and its service."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from coordinator.cli.base import echo_err, friendly
from coordinator.demo import DEMO_PARTICLES, DEMO_REFINE, DEMO_REPEAT
from coordinator.cli.options import SPIN_MS, forearm_option, gpus_option, kernel_option, kernel_overrides, wrist_cut_option


# --- track ------------------------------------------------------------------------

# the options of a sequence directory's frames; the rest are the filter's and its
# evaluator's, shared with `phalanx live` (_filter_options)
SEQUENCE_OPTIONS = ("--stride", "--max-frames", "--frames-of", "--segment-on", "--resume")


def _track_option_list() -> list:
    return [
        click.option("--model", type=click.Choice(["simple", "constrained", "motion"]), default="motion",
                     show_default=True, help="System model (seed 4.3)."),
        click.option("--motion-model", type=click.Path(exists=True, dir_okay=False), default=None,
                     help="Motion model file from `phalanx train motion`: the motion model itself, and for "
                          "simple/constrained the training poses' variance (Sigma_global, eq. 4.3)."),
        click.option("--particles", type=click.IntRange(1), default=256, show_default=True,
                     help="Particles of the filter (its state size, Algorithm 3)."),
        click.option("--repeat", type=click.IntRange(1), default=5, show_default=True,
                     help="Filter iterations (propagate, weigh, resample) per frame."),
        click.option("--sigma", type=click.FloatRange(0, min_open=True), default=None,
                     help="Noise scale (default 0.1 simple/constrained, 1.0 motion)."),
        click.option("--gamma", type=click.FloatRange(0, min_open=True), default=0.5, show_default=True,
                     help="Likelihood scale of the weights, exp(-gamma * chamfer) (eq. 2.11); larger at low "
                          "resolutions (the demo uses 6 at 128 px)."),
        click.option("--resampling", type=click.Choice(["multinomial", "systematic"]), default="multinomial",
                     show_default=True, help="How particles are drawn after each iteration (Algorithm 2)."),
        click.option("--cameras", default=None, help="Comma-separated subset of camera names."),
        click.option("--stride", type=click.IntRange(1), default=1, show_default=True,
                     help="Process every n-th frame (4.4)."),
        click.option("--metric", type=click.Choice(["chamfer", "half_rendered", "half_camera", "ssd"]),
                     default="chamfer", show_default=True,
                     help="Image distance: the two-sided chamfer, one of its terms alone (half_rendered: Fig. "
                          "2.5, half_camera: Fig. 2.6), or the XOR pixel count (ssd)."),
        click.option("--init", default="auto", show_default=True,
                     help="Initial pose: auto, truth, keypoints, or a file (.npy/.json/.txt, 27 values)."),
        click.option("--hand", type=click.Path(exists=True, dir_okay=False), default=None,
                     help="Hand shape (hand.toml); default: the sequence's, else Buchholz's proportions."),
        click.option("--max-frames", type=click.IntRange(1), default=None,
                     help="Track at most this many frames (after --stride)."),
        click.option("--frames-of", type=click.Path(exists=True, dir_okay=False), default=None,
                     help="Track only the frames of this tracks file (a `phalanx live` run's), each with the "
                          "cameras it used: the same frames and seed give the same poses."),
        click.option("--segmenter", type=click.Path(exists=True, dir_okay=False), default=None,
                     help="Segmenter (.npz from `phalanx train segmenter`: skin, background or both); needed for "
                          "kind 'rgb' sequences."),
        click.option("--segment-on", type=click.Choice(["worker", "coordinator"]), default="worker",
                     show_default=True,
                     help="With render workers, where an rgb sequence's colour frames are segmented: on each "
                          "worker (colour frames and the segmenter travel; skin segmenters only) or here "
                          "(silhouettes travel)."),
        click.option("--segment-check", type=click.IntRange(0), default=5, show_default=True,
                     help="Colour frames: check every segmented frame for plausibility (its hand fraction "
                          "against the training masks' and the hand model's projected size at the last "
                          "estimate, its colours against the histograms'); warn at a "
                          "camera's first implausible frame, and once N of its last 2N frames are "
                          "implausible drop it (when at least two and half the cameras remain fine) or stop "
                          "with an error, the tracks file holding the frames done. 0: no checks."),
        click.option("--adapt-segmenter", type=click.FloatRange(0, 1, min_open=True), default=None,
                     help="Colour frames: refit the skin histograms online from the tracked hand's own "
                          "silhouette (inside the model at the estimate: skin; far outside it: not), each "
                          "frame blending in this share; only cameras whose estimate fits its mask (chamfer "
                          "at most 1.5 px, mask plausible) adapt. Off by default: a lost track teaches the "
                          "histograms background as skin (README, \"Choosing a segmenter\"). Segments on "
                          "the coordinator."),
        click.option("--adapted-out", type=click.Path(dir_okay=False), default=None,
                     help="With --adapt-segmenter: write the adapted segmenter to this file at the end."),
        wrist_cut_option("the last estimate's"),
        forearm_option(),
        click.option("--recover", type=click.IntRange(1), default=None,
                     help="When the estimate has lost the hand (its mean distance above 3 px and 3 times that of "
                          "the last good frames) for N frames, start the filter again: from the frame's "
                          "keypoints where the sequence has them (at once), else spread about the last good "
                          "estimate. Default: never."),
        click.option("--refine", type=click.IntRange(0), default=3, show_default=True,
                     help="Rounds of a local search about each frame's estimate (the thumb, each finger, the "
                          "global rotation and the position perturbed in turn, each digit also set to its angles in "
                          "the gestures and the motion model's cluster centres, kept where the chamfer drops; with "
                          "a motion model, within its training range and weakly pulled towards its gestures), "
                          "whose result is the estimate and an eighth of the next frame's particles. 0: the "
                          "seed's filter alone (README, \"Results\")."),
        click.option("--resume", is_flag=True,
                     help="Where --out holds an interrupted run of SEQ with these settings, go on after its last "
                          "frame (the filter restarts at that frame's estimate); a complete file is left as it is, "
                          "one of another take (the file names its take) is refused."),
        click.option("--backend", type=click.Choice(["warp", "numpy"]), default="warp", show_default=True,
                     help="Render and compare with the Warp kernels, or the (slow) numpy reference."),
        click.option("--device", default="cpu", show_default=True, help="Warp device: cpu, cuda, cuda:N."),
        click.option("--seed", type=int, default=0, show_default=True,
                     help="Random seed of the filter: one seed reproduces a run exactly."),
    ]


def _apply(fn, opts):
    for o in reversed(opts):
        fn = o(fn)
    return fn


def _option_name(o) -> str:
    probe = o(lambda: None)
    return probe.__click_params__[0].opts[0]


def _track_options(fn):
    return _apply(fn, _track_option_list())


def _filter_options(fn):
    """The filter's and evaluator's options of `phalanx track`, without those of a sequence's frames."""
    return _apply(fn, [o for o in _track_option_list() if _option_name(o) not in SEQUENCE_OPTIONS])


NEEDS_MOTION_MODEL = (
    "--model motion (the default) needs --motion-model FILE: add --motion-model motion.npz, made by "
    "`phalanx train motion TRAIN_SEQ --out motion.npz`, or track without a learned model: --model constrained")


def _track_settings(seq_dir: str, kw: dict):
    """The TrackSettings of the options in ``kw``, once SEQ itself has been checked:
    a broken sequence is the first thing to fix, whatever the options say."""
    from common.camera import load_calibration, select_cameras
    from common.sequence import Sequence

    from coordinator.track import TrackSettings

    cams = kw.pop("cameras")
    names = [c.strip() for c in cams.split(",") if c.strip()] if cams else None
    with Sequence.open(seq_dir) as seq:
        select_cameras(load_calibration(seq.calibration_path), names or list(seq.info.cameras))
    if kw["model"] == "motion" and not kw["motion_model"]:
        raise click.UsageError(NEEDS_MOTION_MODEL)
    if "kernel" in kw:
        kw["kernel"] = kernel_overrides(kw["kernel"], kw["device"])
    return TrackSettings(cameras=names, **kw)


def _remote_options(fn):
    opts = [
        click.option("--auth-dir", type=click.Path(file_okay=False), default=None,
                     help="CURVE keys from `phalanx keys DIR`: only workers with keys in DIR/clients may join."),
        click.option("--insecure", is_flag=True,
                     help="Accept workers without --auth-dir on an address other machines can reach (tcp://*:PORT, "
                          "a host name): anyone who reaches it may join. Without it such a --listen is refused; "
                          "127.0.0.1 needs neither."),
        click.option("--heartbeat", "heartbeat_s", type=click.FloatRange(0, min_open=True), default=0.2,
                     show_default=True, help="Seconds between heartbeats (PINGs) to each worker."),
        click.option("--heartbeat-timeout", "heartbeat_timeout_s", type=click.FloatRange(0, min_open=True),
                     default=0.8, show_default=True,
                     help="An idle worker silent this long after a heartbeat is lost, so one that stops is lost "
                          "within --heartbeat-timeout + --heartbeat (1 s by default); one busy with a request, a "
                          "new frame or its set-up is judged by its deadline, below."),
        click.option("--deadline", "deadline_s", type=click.FloatRange(0, min_open=True), default=60.0,
                     show_default=True,
                     help="Seconds a worker has to answer one filter iteration before its work is re-sent."),
        click.option("--peer-rate", "peer_rate", type=click.FloatRange(0), default=50.0, show_default=True,
                     help="Messages a second one peer may send beyond the answers it owes (one per request and "
                          "per heartbeat), in bursts of as many: more are dropped unread, and a peer that goes "
                          "on flooding is cut off (its connection closed; a worker is lost). 0: no limit."),
        click.option("--wait-workers", "wait_workers_s", type=click.FloatRange(0, min_open=True), default=300.0,
                     show_default=True,
                     help="Seconds to wait for the expected workers to register, and for a worker that answers "
                          "when a frame has none left; then the run ends with an error."),
        click.option("--spin-ms", "spin_s", type=SPIN_MS, default="auto", show_default=True,
                     help="While results are due, poll this many ms without sleeping before blocking (and so "
                          "do --workers' local workers): saves thread wake-ups per round trip, costs a core each. "
                          "auto: 5 when every worker renders on CUDA and cores are left, else 0."),
        click.option("--trace", "trace_dir", type=click.Path(file_okay=False), default=None,
                     help="Write per-request timestamps of the coordinator (and of --workers' local workers) "
                          "to DIR/<role>-<pid>.jsonl; `python -m coordinator.bench.trace_report DIR` splits "
                          "each round trip into its steps."),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


def _worker_options(fn):
    """Where the rendering runs (track and live): local workers, their GPUs, a
    --listen for external ones, and the kernel's flags."""
    opts = [
        click.option("--workers", type=click.IntRange(0), default=0, show_default=True,
                     help="Render on N local worker processes over ZeroMQ (0: in this process)."),
        gpus_option(),
        click.option("--listen", default=None, help="Bind address for external workers, e.g. tcp://*:5555."),
        click.option("--expect-workers", type=click.IntRange(1), default=None,
                     help="With --listen: wait for this many workers before tracking."),
        kernel_option("In this process, or on the local workers of --workers (the same flags on their command "
                      "line); a worker that joins --listen applies its own `phalanx worker --kernel`: the kernel "
                      "runs where the worker runs."),
    ]
    for o in reversed(opts):
        fn = o(fn)
    return fn


def check_worker_options(workers: int, listen: str | None, expect_workers: int | None) -> None:
    """--listen alone names no worker to wait for: a UsageError."""
    if listen and not workers and not expect_workers:
        raise click.UsageError("--listen needs --expect-workers N (or --workers N to spawn them)")


def _remote_settings(kw: dict):
    from coordinator.service.remote import RemoteSettings

    return RemoteSettings(**{k: kw.pop(k) for k in ("heartbeat_s", "heartbeat_timeout_s", "deadline_s",
                                                    "wait_workers_s", "peer_rate", "spin_s", "trace_dir")})


def _interruptible(out: str, resume: bool, run):
    """``run()`` (a run into the tracks file ``out``) with Ctrl-C and SIGTERM ending
    it as one line on stderr, the frames ``out`` holds and how to go on
    (``coordinator.interrupt``), and exit status 130 (SIGINT) or 143 (SIGTERM);
    the file is left valid, as after any error."""
    from coordinator.interrupt import Terminated, file_state, interrupted_line, terminate_as_exit

    before = file_state(out)
    try:
        with terminate_as_exit():
            return run()
    except (KeyboardInterrupt, Terminated) as e:
        echo_err(interrupted_line(out, before, resume))
        sys.exit(e.code if isinstance(e, Terminated) else 130)


@click.command()
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Tracks file to write (.npz).")
@_track_options
@_worker_options
@_remote_options
@friendly(warp=True)
def track(seq, out, workers, gpus, listen, expect_workers, auth_dir, insecure, **kw):
    """Track the hand through the sequence SEQ.

    Ctrl-C or SIGTERM stops the run with the frames done in --out (valid, not
    complete), says how many, and exits 130 or 143; --resume goes on from there.
    """
    resume = kw.pop("resume")
    remote = _remote_settings(kw)
    settings = _track_settings(seq, kw)
    if workers or listen:
        from coordinator.service.launch import run_distributed

        check_worker_options(workers, listen, expect_workers)
        summary = _interruptible(out, resume, lambda: run_distributed(
            seq, out, settings, workers=workers, listen=listen, expect_workers=expect_workers, auth_dir=auth_dir,
            remote=remote, log=echo_err, insecure=insecure, resume=resume, gpus=gpus))
    else:
        from coordinator.track import run_track

        if remote.trace_dir:
            raise click.UsageError("--trace times the round trips to render workers: give --workers N or --listen")
        summary = _interruptible(out, resume, lambda: run_track(seq, out, settings, log=echo_err, resume=resume))
    click.echo(summary.line())


# --- cluster: coordinator, worker, keys ---------------------------------------------

@click.command()
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--listen", required=True, help="Bind address, e.g. tcp://*:5555 (tcp://*:0: any free port).")
@click.option("--expect-workers", type=click.IntRange(1), required=True,
              help="Workers to wait for before tracking (more may join later).")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Tracks file to write (.npz).")
@click.option("--address-file", type=click.Path(dir_okay=False), default=None,
              help="Write the address workers should connect to into this file (atomically) once bound.")
@_track_options
@_remote_options
@friendly(warp=True)
def coordinator(seq, listen, expect_workers, out, address_file, auth_dir, insecure, **kw):
    """Run the particle filter of SEQ for render workers that connect to --listen."""
    from coordinator.service.launch import run_distributed

    resume = kw.pop("resume")
    remote = _remote_settings(kw)
    settings = _track_settings(seq, kw)
    summary = _interruptible(out, resume, lambda: run_distributed(
        seq, out, settings, listen=listen, expect_workers=expect_workers, auth_dir=auth_dir, remote=remote,
        address_file=address_file, progress=False, log=echo_err, insecure=insecure, resume=resume))
    click.echo(summary.line())


@click.command()
@click.option("--connect", required=True, help="The coordinator's address, e.g. tcp://node01:5555.")
@click.option("--device", default="cpu", show_default=True, help="Warp device: cpu or cuda:N.")
@click.option("--name", default=None, help="Worker name, for logs (default HOST-PID); printable characters only.")
@click.option("--auth-dir", type=click.Path(exists=True, file_okay=False), default=None,
              help="CURVE keys: DIR/server.key and DIR/<key-name>.key_secret.")
@click.option("--key-name", default="worker", show_default=True, help="Which client key pair of --auth-dir.")
@click.option("--timeout", "timeout_s", type=click.FloatRange(0, min_open=True), default=60.0,
              show_default=True, help="Exit when the coordinator has been silent this many seconds.")
@click.option("--threads", type=click.IntRange(1), default=None,
              help="Kernel threads on the CPU device (default: up to 8, one per core).")
@click.option("--spin-ms", "spin_s", type=SPIN_MS, default="auto", show_default=True,
              help="After each message, poll this many ms without sleeping before blocking: the next request "
                   "of a tracking loop is picked up without a thread wake-up, at the cost of a core. "
                   "auto: 5 on a CUDA device, 0 on the CPU.")
@click.option("--trace", "trace_dir", type=click.Path(file_okay=False), default=None,
              help="Write per-request timestamps to DIR/worker-<pid>.jsonl when the worker leaves "
                   "(see `phalanx coordinator --trace`).")
@kernel_option("This worker's kernels: the kernel runs where the worker runs, and `phalanx track --kernel` "
               "reaches only the workers that it starts itself (--workers); the image size comes with the "
               "coordinator's set-up.")
@click.option("--protocol-version", type=int, default=None, hidden=True,
              help="Speak another protocol version (to test that coordinators refuse it).")
# the worker's own refusals (a coordinator that says no, a message out of turn) are RuntimeErrors
@friendly(warp=True, expected=(RuntimeError,))
def worker(connect, device, name, auth_dir, key_name, timeout_s, threads, spin_s, trace_dir, kernel,
           protocol_version):
    """Serve render requests of the coordinator at --connect until it says goodbye."""
    from common.protocol import PROTOCOL_VERSION
    from common.trace import trace_to
    from worker.server import WorkerOptions, run_worker

    overrides = kernel_overrides(kernel, device)  # a bad field fails before connecting
    trace_to(trace_dir)  # the server makes its Trace without a directory

    opts = WorkerOptions(connect, device, name, auth_dir, key_name, threads, timeout_s,
                         protocol_version=PROTOCOL_VERSION if protocol_version is None else protocol_version,
                         spin_s=spin_s, kernel=overrides)
    sys.exit(run_worker(opts))


@click.command()
@click.argument("key_dir", type=click.Path(file_okay=False))
@click.option("--client", default="worker", show_default=True,
              help="Name of the client key pair to add (run again with another name for more).")
@friendly
def keys(key_dir, client):
    """Make CURVE keys in KEY_DIR: the coordinator's pair and one worker pair (see docs/distributed.md)."""
    from common.curve import make_keys

    written = make_keys(key_dir, client)
    for path in written:
        click.echo(f"wrote {path}")


# --- evaluate ---------------------------------------------------------------------

@click.command()
@click.argument("tracks", type=click.Path(exists=True, dir_okay=False))
@click.argument("seq", type=click.Path(exists=True, file_okay=False))
@click.option("--classifier", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Gesture classifier from `phalanx train classifier`.")
@click.option("--threshold", type=click.FloatRange(0, min_open=True), default=2.5, show_default=True,
              help="Keypoint threshold, world units (5.1).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None, help="Also write the report as JSON.")
@click.option("--plot", type=click.Path(dir_okay=False), default=None,
              help="Also draw the per-frame keypoint error against the threshold (PNG).")
@friendly
def evaluate(tracks, seq, classifier, threshold, json_out, plot):
    """Score TRACKS against the labels and ground truth of SEQ (4.1, 5.1)."""
    from coordinator.evaluation.report import evaluate_files, format_report

    report = evaluate_files(tracks, seq, classifier, threshold)
    click.echo(format_report(report))
    if json_out:
        from common.atomic import atomic_write_bytes

        atomic_write_bytes(Path(json_out), json.dumps(report, indent=1).encode())
    if plot:
        from coordinator.evaluation.report import plot_report

        plot_report(report, plot)


# --- demo -------------------------------------------------------------------------

@click.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Folder for everything the demo makes (default: a new temporary folder, which is kept "
                   "and whose path the demo prints first).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Random seed of the sequences, the training and the filter.")
@click.option("--particles", type=click.IntRange(1), default=DEMO_PARTICLES, show_default=True,
              help="Particles of the filter.")
@click.option("--repeat", type=click.IntRange(1), default=DEMO_REPEAT, show_default=True,
              help="Filter iterations per frame.")
@click.option("--refine", type=click.IntRange(0), default=DEMO_REFINE, show_default=True,
              help="Rounds of the local search about each frame's estimate (phalanx track's default is 3; "
                   "0: the seed's filter alone).")
@click.option("--transitions", type=click.IntRange(6), default=12, show_default=True,
              help="Transitions of the test sequence (the training one has 3x as many).")
@click.option("--gamma", type=click.FloatRange(0, min_open=True), default=6.0, show_default=True,
              help="Likelihood scale; at 128-pixel images the seed's 0.5 leaves the weights nearly uniform.")
@friendly(warp=True)
def demo(out_dir, seed, particles, repeat, refine, transitions, gamma):
    """Synthesise, train, track and evaluate, end to end, with a contact sheet.

    Without --out everything goes to a new folder under the system's temporary
    directory ($TMPDIR, else /tmp), named phalanx-demo- and eight random
    characters; the demo prints its path first and leaves it in place.
    """
    from coordinator.demo import run_demo

    if out_dir is None:
        import tempfile

        out_dir = tempfile.mkdtemp(prefix="phalanx-demo-")
        click.echo(f"writing to a temporary folder: {out_dir} (kept; --out DIR chooses the folder)")
    run_demo(out_dir, seed=seed, particles=particles, repeat=repeat, transitions=transitions,
             gamma=gamma, echo=click.echo, refine=refine)
