"""Start render workers on this machine as separate processes and always take them down.

Each worker is a fresh interpreter running `phalanx worker` (``subprocess``,
so nothing is ever forked from a process that may hold CUDA state).  Warp's
kernel cache renames finished builds into place, so workers that compile the
same kernel at once do not corrupt it and need no pre-warming.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Callable


def worker_devices(n: int, device: str, gpus: list[int] | None = None, count: int | None = None) -> list[str]:
    """Devices of ``n`` workers: ``cuda`` puts worker i on GPU i mod the GPUs
    (``gpus``, e.g. ``--gpus 0,2``; default every GPU Warp sees, ``count`` of
    them: Warp's count unless given); others are used as given."""
    if device != "cuda":
        if gpus:
            raise ValueError(f"--gpus: the workers render on {device}, not on --device cuda")
        return [device] * n
    if count is None:
        import warp as wp

        count = wp.get_cuda_device_count()
    if count < 1:
        raise ValueError("--device cuda: Warp sees no CUDA device here (use --device cpu)")
    ids = list(range(count)) if not gpus else [int(g) for g in gpus]
    bad = [g for g in ids if not 0 <= g < count]
    if bad or len(set(ids)) != len(ids):
        raise ValueError(f"--gpus {','.join(map(str, ids))}: expected distinct GPUs of 0 to {count - 1} "
                         f"(Warp sees {count})")
    return [f"cuda:{ids[i % len(ids)]}" for i in range(n)]


def worker_command(connect: str, device: str, name: str, auth_dir: str | None = None,
                   timeout_s: float | None = None, threads: int | None = None,
                   spin_s: float | None = None, verbose: bool | None = None,
                   trace_dir: str | os.PathLike[str] | None = None, kernel: dict | None = None) -> list[str]:
    """The ``phalanx worker`` command line of a local worker (``verbose`` None: as
    this process's Warp was set, common.warp_setup; ``kernel``: KernelConfig
    fields, passed on as ``--kernel NAME=VALUE``)."""
    from common.warp_setup import warp_verbose

    from coordinator.cli.options import kernel_arguments

    cmd = [sys.executable, "-m", "coordinator.cli"]
    if warp_verbose() if verbose is None else verbose:
        cmd.append("--verbose")
    cmd += ["worker", "--connect", connect, "--device", device, "--name", name]
    if threads is not None:
        cmd += ["--threads", str(threads)]
    if spin_s is not None:  # None: the worker's "auto"
        cmd += ["--spin-ms", f"{spin_s * 1e3:g}"]
    if auth_dir:
        cmd += ["--auth-dir", str(auth_dir)]
    if timeout_s is not None:
        cmd += ["--timeout", str(timeout_s)]
    if trace_dir:
        cmd += ["--trace", str(trace_dir)]
    cmd += kernel_arguments(kernel or {})
    return cmd


class LocalWorkers:
    """``n`` worker processes connected to ``connect``; a context manager that ends them on exit.

    ``kernel``: KernelConfig fields every worker applies (``phalanx worker --kernel``).
    On exit (normal, exception or Ctrl-C) each worker gets ``grace_s`` to leave
    on its own (after the coordinator's BYE), then SIGTERM, then SIGKILL.
    """

    def __init__(self, n: int, connect: str, device: str = "cpu", auth_dir: str | None = None,
                 log: Callable[[str], None] = print, grace_s: float = 5.0, prefix: str = "local",
                 timeout_s: float | None = None, spin_s: float | None = None,
                 trace_dir: str | os.PathLike[str] | None = None, kernel: dict | None = None,
                 gpus: list[int] | None = None):
        if n < 1:
            raise ValueError(f"workers: expected at least 1, got {n}")
        self.devices = worker_devices(n, device, gpus)
        self.spin_s = spin_s
        self.connect = connect
        self.auth_dir = auth_dir
        self.log = log
        self.grace_s = grace_s
        self.prefix = prefix
        self.timeout_s = timeout_s
        self.trace_dir = trace_dir
        self.kernel = dict(kernel or {})
        self.procs: list[subprocess.Popen] = []

    def start(self) -> "LocalWorkers":
        try:
            # CPU workers share the cores instead of each taking all of them
            cpu_threads = max(1, (os.cpu_count() or 1) // len(self.devices))
            for i, dev in enumerate(self.devices):
                threads = cpu_threads if dev.startswith("cpu") else None
                cmd = worker_command(self.connect, dev, f"{self.prefix}-{i}", self.auth_dir, self.timeout_s,
                                     threads, self.spin_s, trace_dir=self.trace_dir, kernel=self.kernel)
                self.procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL))
        except BaseException:
            self.stop()
            raise
        self.log(f"[launch] started {len(self.procs)} workers on {sorted(set(self.devices))} "
                 f"(pids {[p.pid for p in self.procs]})")
        return self

    def stop(self) -> None:
        end = time.monotonic() + self.grace_s
        for p in self.procs:
            try:
                p.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        alive = [p for p in self.procs if p.poll() is None]
        for p in alive:
            p.terminate()
        for p in alive:
            try:
                p.wait(3.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if alive:
            self.log(f"[launch] terminated {len(alive)} workers that had not left")

    def __enter__(self) -> "LocalWorkers":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def local_listen(stack: ExitStack) -> str:
    """Where a coordinator with only local workers binds: an ipc:// socket in a
    private folder of its own (removed with ``stack``), where this platform's
    ZeroMQ has ipc, else an ephemeral loopback TCP port."""
    import shutil
    import tempfile

    import zmq

    if not zmq.has("ipc"):
        return "tcp://127.0.0.1:*"
    folder = tempfile.mkdtemp(prefix="phalanx-")
    stack.callback(shutil.rmtree, folder, True)
    return f"ipc://{folder}/coordinator"


def check_service(workers: int, listen: str | None, expect_workers: int | None, auth_dir: str | None,
                  insecure: bool) -> None:
    """What ``render_service`` refuses, checked before any other work: a
    reachable ``listen`` without keys (``remote.check_listen``), counts that
    name no worker."""
    from coordinator.service.remote import check_listen

    if listen is not None:
        check_listen(listen, auth_dir, insecure)
    if workers < 0 or (expect_workers is not None and expect_workers < 1):
        raise ValueError("workers / expect_workers: expected positive counts")
    if not (expect_workers or workers):
        raise ValueError("give --workers N (spawn local workers) or --expect-workers N (wait for them)")


def render_service(stack: ExitStack, shape, cameras, settings, *, workers: int = 0, listen: str | None = None,
                   expect_workers: int | None = None, auth_dir: str | None = None, remote=None,
                   address_file: str | Path | None = None, log: Callable[[str], None] = print,
                   insecure: bool = False, segmenter=None, gpus: list[int] | None = None):
    """A ``RemoteEvaluator`` on ``listen`` (None: a private local socket) with
    ``workers`` local worker processes or ``expect_workers`` registered, its
    shutdown (BYE, the workers' exit) on ``stack``: the render service of
    ``run_distributed`` and ``phalanx live``."""
    from common.atomic import atomic_write_bytes

    from coordinator.interrupt import terminate_as_exit
    from coordinator.service.remote import RemoteEvaluator, RemoteSettings

    check_service(workers, listen, expect_workers, auth_dir, insecure)
    external = listen is not None  # workers of other processes may join
    n = expect_workers or workers
    # SIGTERM (scancel, a service manager) unwinds like Ctrl-C, so workers get BYE and are reaped
    stack.enter_context(terminate_as_exit())
    if listen is None:
        listen = local_listen(stack)
    remote = remote or RemoteSettings()
    ev = stack.enter_context(RemoteEvaluator(listen, shape, cameras, settings.chamfer_settings(),
                                             remote, auth_dir, log, segmenter, insecure))
    if address_file:
        atomic_write_bytes(Path(address_file), (ev.connect_address + "\n").encode())
        log(f"[coordinator] wrote the address {ev.connect_address} to {address_file}")
    if workers:
        local = ev.endpoint.replace("0.0.0.0", "127.0.0.1").replace("//*:", "//127.0.0.1:")
        # the local workers spin as long as the coordinator does (None: each its "auto")
        stack.enter_context(LocalWorkers(workers, local, settings.device, auth_dir, log,
                                         spin_s=remote.spin_s, trace_dir=remote.trace_dir,
                                         kernel=settings.kernel, gpus=gpus))
        # BYE before the launcher waits for the workers to leave
        stack.callback(ev.say_goodbye)
    if settings.kernel and external:
        # the kernel runs where the worker runs
        log(f"[coordinator] the kernel overrides {settings.kernel} go to local workers only; workers that "
            f"join {ev.connect_address} apply their own `phalanx worker --kernel`")
    ev.wait_for_workers(n)
    return ev


def run_distributed(seq_dir: str | Path, out: str | Path, settings, *, workers: int = 0,
                    listen: str | None = None, expect_workers: int | None = None,
                    auth_dir: str | None = None, remote=None, address_file: str | Path | None = None,
                    progress: bool = True, log: Callable[[str], None] = print, insecure: bool = False,
                    resume: bool = False, gpus: list[int] | None = None):
    """``run_track`` with a ``RemoteEvaluator``: spawn ``workers`` local workers, or wait for
    ``expect_workers`` external ones on ``listen``; returns the TrackSummary.

    An rgb sequence's colour frames are segmented on the workers (the segmenter's
    tables go out in CONFIGURE) unless ``settings.segment_on`` is "coordinator".
    A ``listen`` address other machines can reach needs ``auth_dir`` (CURVE keys)
    or ``insecure`` (``coordinator.service.remote.check_listen``)."""
    from common.camera import load_calibration, select_cameras
    from common.segmentation import SkinSegmenter, check_segmentable
    from common.sequence import Sequence

    from coordinator.track import load_hand, plan_run, run_track

    check_service(workers, listen, expect_workers, auth_dir, insecure)  # before the sequence is read
    seq_dir = Path(seq_dir)
    seq = Sequence.open(seq_dir)
    cameras = select_cameras(load_calibration(seq.calibration_path), settings.cameras or list(seq.info.cameras))
    shape = load_hand(seq_dir, settings.hand)
    segmenter = SkinSegmenter.load(settings.segmenter) if settings.segmenter and seq.info.kind == "rgb" else None
    # before any worker starts: an rgb sequence needs a segmenter for every camera,
    # a file to resume must be of this take and run, every image to track must be there
    check_segmentable(seq, [c.name for c in cameras], segmenter)
    plan_run(seq, out, settings, [c.name for c in cameras], resume)
    if settings.segment_on != "worker":
        segmenter = None
    with ExitStack() as stack:
        ev = render_service(stack, shape, cameras, settings, workers=workers, listen=listen,
                            expect_workers=expect_workers, auth_dir=auth_dir, remote=remote,
                            address_file=address_file, log=log, insecure=insecure, segmenter=segmenter,
                            gpus=gpus)
        summary = run_track(seq_dir, out, settings, evaluator=ev, progress=progress, log=log, resume=resume)
        log(f"[coordinator] {ev.stats_line()}")
        return summary
