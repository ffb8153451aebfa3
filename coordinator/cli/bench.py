"""`phalanx bench`: comparisons per second of every backend, or end-to-end tracking speed.

Kernel mode (default) times, in one run so that ratios are honest, the numpy
reference, the naive OpenCV pipeline, the Warp kernel on the CPU (one thread,
and split over every core) and on CUDA when present, for each image size and
batch, on the same bench scene (``coordinator.bench.scene``).  ``--end-to-end`` times
``run_track`` instead (``coordinator.bench.e2e``); ``--fuzz N`` sends N fuzzed
messages to a live coordinator and a live worker (``coordinator.bench.fuzz``)
and fails when one crashed, hung or answered wrong.  Benchmarks are commands,
not tests: nothing here asserts a speed.
"""
from __future__ import annotations

import json
import shlex
import sys

import click

from coordinator.cli.base import friendly
from coordinator.cli.options import SPIN_MS, kernel_arguments, kernel_option, kernel_overrides

QUICK = {"sizes": "64", "batches": "16", "repeats": 1, "numpy_batch": 2, "opencv_batch": 16}


def _ints(text: str, what: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers, got {text!r}", param_hint=what) from None
    if not values or min(values) < 1:
        raise click.BadParameter(f"expected positive integers, got {text!r}", param_hint=what)
    return values


def _command_line() -> str:
    """The command as typed: ``phalanx bench ...`` or ``python -m coordinator.bench ...``."""
    args = sys.argv[1:]
    if args[:1] == ["bench"]:
        return "phalanx bench " + " ".join(shlex.quote(a) for a in args[1:])
    if sys.argv[0].endswith(("bench.py", "bench/__main__.py")):
        return "python -m coordinator.bench " + " ".join(shlex.quote(a) for a in args)
    return " ".join(shlex.quote(a) for a in sys.argv)


def _backends(devices: list[str]) -> list[str]:
    import warp as wp

    out = ["numpy", "opencv"]
    if "cpu" in devices:
        out += ["warp-cpu", "warp-cpu-threads"]
    if "cuda" in devices and wp.get_cuda_device_count() > 0:
        out.append("warp-cuda")
    return out


def _table(measurements: list, backends: list[str]) -> str:
    """One row per (size, batch): comparisons/s per backend, (x ratio to OpenCV)."""
    from collections import defaultdict

    rows = defaultdict(dict)
    for m in measurements:
        rows[(m.size, m.batch)][m.backend] = m
    width = 24
    lines = ["size  batch x cams | " + " | ".join(f"{b:>{width}}" for b in backends)]
    lines.append("-" * len(lines[0]))
    for (size, batch), by in sorted(rows.items()):
        cams = next(iter(by.values())).cameras
        ref = by.get("opencv")
        cells = []
        for b in backends:
            m = by.get(b)
            if m is None:
                cells.append(f"{'-':>{width}}")
                continue
            rate = m.comparisons_per_second
            ratio = f" (x{rate / ref.comparisons_per_second:.2f})" if ref else ""
            sub = "*" if m.evaluated < m.batch else " "
            cells.append(f"{rate:>13,.0f}{sub}{ratio:>10}")
        lines.append(f"{size:>4} {batch:>6} x {cams:<4}| " + " | ".join(cells))
    lines.append("comparisons per second (wall clock, median of the repeats); (xR): ratio to the OpenCV "
                 "pipeline in the same run; *: timed on a sub-batch of the candidates (numpy and OpenCV "
                 "cost the same per candidate at any batch size)")
    return "\n".join(lines)


@click.command("bench")
@click.option("--sizes", default="128,384", show_default=True, help="Square image sizes, comma-separated.")
@click.option("--batches", default="256,1024,4096", show_default=True,
              help="Candidates per evaluation, comma-separated.")
@click.option("--cameras", type=click.IntRange(1), default=5, show_default=True,
              help="Cameras of the bench scene (and of --end-to-end's synthetic sequence).")
@click.option("--devices", default="cpu,cuda", show_default=True,
              help="Warp devices to time (cuda is skipped where Warp sees none).")
@click.option("--repeats", type=click.IntRange(1), default=3, show_default=True,
              help="Timed repeats per measurement (after one warm-up).")
@click.option("--numpy-batch", type=click.IntRange(1), default=4, show_default=True,
              help="Candidates the numpy reference is timed on.")
@click.option("--opencv-batch", type=click.IntRange(1), default=128, show_default=True,
              help="Candidates the OpenCV pipeline is timed on.")
@click.option("--threads", type=click.IntRange(1), default=None,
              help="Threads of warp-cpu-threads (default: LocalEvaluator's, one per core).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False), default=None,
              help="Also write every measurement, with the machine and the command, to this file.")
@click.option("--quick", is_flag=True, help="A seconds-long smoke run (64 px, 16 candidates, 1 repeat).")
@click.option("--end-to-end", "end_to_end", is_flag=True,
              help="Time run_track (frames/s and a per-iteration breakdown) instead of the kernels.")
@click.option("--particles", type=click.IntRange(1), default=1024, show_default=True, help="End-to-end only.")
@click.option("--repeat", type=click.IntRange(1), default=10, show_default=True,
              help="End-to-end only: filter iterations per frame.")
@click.option("--size", type=click.IntRange(16), default=128, show_default=True, help="End-to-end only.")
@click.option("--frames", type=click.IntRange(2), default=10, show_default=True, help="End-to-end only.")
@click.option("--device", default="cpu", show_default=True, help="End-to-end only: the evaluators' device.")
@click.option("--workers", type=click.IntRange(0), default=0, show_default=True,
              help="End-to-end only: render on N local worker processes over ZeroMQ (0: in process).")
@click.option("--seq", type=click.Path(exists=True, file_okay=False), default=None,
              help="End-to-end only: track this sequence instead of a fresh synthetic one.")
@click.option("--spin-ms", "spin_s", type=SPIN_MS, default="auto", show_default=True,
              help="End-to-end with --workers: coordinator and workers poll this long without sleeping (auto: "
                   "as phalanx track decides); --transport: the spinning rows' window (auto: 5).")
@click.option("--trace", "trace_dir", type=click.Path(file_okay=False), default=None,
              help="End-to-end with --workers: the coordinator and its workers write per-request timestamps to "
                   "DIR (split them with `python -m coordinator.bench.trace_report DIR`).")
@click.option("--transport", is_flag=True,
              help="Time the round trip of one EVAL and its RESULT (--particles poses, --cameras) to a "
                   "stand-in worker process: TCP and IPC, blocking and spinning.")
@click.option("--filter", "filter_only", is_flag=True,
              help="Time the particle filter's own arithmetic an iteration (propagate, weights, resample, "
                   "estimate) for each system model, with a stand-in evaluator (--particles, --repeat, "
                   "--cameras, --frames; --repeats trials).")
@click.option("--busy-ms", type=click.FloatRange(0), default=1.2, show_default=True,
              help="--filter only: how long the stand-in evaluator sleeps a batch (not in the figure).")
@click.option("--fuzz", "fuzz_n", type=click.IntRange(1), default=None,
              help="Send N fuzzed messages (mutations of valid ones) to a live coordinator with a tracking loop "
                   "and to a live worker; report crashes, hangs and their memory.")
@click.option("--fuzz-targets", default="coordinator,worker", show_default=True,
              help="--fuzz only: which processes to fuzz.")
@click.option("--probe-every", type=click.IntRange(1), default=500, show_default=True,
              help="--fuzz only: a valid request (REGISTER to the coordinator; PING and EVAL to the worker) "
                   "after every this many messages, which must be answered within --timeout.")
@click.option("--timeout", "timeout_s", type=click.FloatRange(0, min_open=True), default=10.0, show_default=True,
              help="--fuzz only: seconds a probe may take before it counts as a hang.")
@click.option("--fuzz-logs", type=click.Path(file_okay=False), default=None,
              help="--fuzz only: keep the fuzzed processes' logs in DIR (coordinator.log, worker.log).")
@kernel_option("Applies to every Warp backend timed (a field only CUDA takes, e.g. block_dim, wants --devices "
               "cuda), and --end-to-end to its evaluator or its --workers.")
@friendly(warp=True)
def bench(sizes, batches, cameras, devices, repeats, numpy_batch, opencv_batch, threads, json_out, quick,
          end_to_end, particles, repeat, size, frames, device, workers, seq, spin_s, trace_dir, transport,
          filter_only, busy_ms, fuzz_n, fuzz_targets, probe_every, timeout_s, fuzz_logs, kernel):
    """Comparisons per second of the numpy reference, the naive OpenCV pipeline and the
    Warp kernel (CPU, CUDA), or with --end-to-end the tracker's frames per second."""
    import warp as wp

    from coordinator.bench.env import environment

    command = _command_line()
    device_list = [d.strip() for d in devices.split(",") if d.strip()]
    if quick:
        sizes, batches, repeats = QUICK["sizes"], QUICK["batches"], QUICK["repeats"]
        numpy_batch, opencv_batch = QUICK["numpy_batch"], QUICK["opencv_batch"]
        if end_to_end:
            size, particles, repeat, frames = 32, 16, 2, 2
    has_cuda = wp.get_cuda_device_count() > 0
    warp_devices = ["cpu"] + (["cuda:0"] if "cuda" in device_list and has_cuda else [])
    if end_to_end + transport + filter_only + (fuzz_n is not None) > 1:
        raise click.UsageError("--end-to-end, --transport, --filter and --fuzz are modes: give one")
    if trace_dir and not (end_to_end and workers):
        raise click.UsageError("--trace times the round trips to render workers: give --end-to-end --workers N")
    from common.netpoll import AUTO_SPIN_S
    # a bad field fails before anything is timed, on each kind of device that runs the kernel
    overrides = {}
    for d in [device] if end_to_end else [d for d in ("cpu", "cuda") if d in device_list] or ["cpu"]:
        overrides = kernel_overrides(kernel, d)
    if fuzz_n is not None:
        from coordinator.bench.fuzz import run_fuzz

        targets = tuple(t.strip() for t in fuzz_targets.split(",") if t.strip())
        bad = [t for t in targets if t not in ("coordinator", "worker")]
        if bad or not targets:
            raise click.BadParameter(f"expected coordinator and/or worker, got {fuzz_targets!r}",
                                     param_hint="--fuzz-targets")
        report = {"schema": "phalanx-bench/1", "mode": "fuzz", "command": command, **environment(["cpu"])}
        results = run_fuzz(fuzz_n, targets, probe_every, timeout_s, log=click.echo, log_dir=fuzz_logs)
        report["fuzz"] = [r.to_dict() for r in results]
        if json_out:
            _write_json(json_out, report)
        if not all(r.ok for r in results):
            raise click.ClickException("the fuzz found a crash, a hang or a wrong answer (above)")
        return
    if filter_only:
        from coordinator.bench.filter import run_filter

        report = {"schema": "phalanx-bench/1", "mode": "filter", "command": command, **environment(["cpu"])}
        if quick:
            particles, repeat, frames, repeats = 64, 2, 2, 1
        click.echo(f"phalanx bench --filter: {particles} particles x repeat {repeat}, {cameras} cameras, "
                   f"{frames} frames a trial, the stand-in evaluator busy {busy_ms:g} ms a batch (not counted)")
        report["filter"] = [r.to_dict() for r in run_filter(particles, repeat, cameras, frames, repeats, busy_ms,
                                                            log=click.echo)]
    elif transport:
        from coordinator.bench.transport import run_transport

        report = {"schema": "phalanx-bench/1", "mode": "transport", "command": command,
                  **environment(["cpu"])}
        trips = 30 if quick else 500
        click.echo(f"phalanx bench --transport: EVAL of {particles} poses, RESULT for {cameras} cameras, "
                   f"{trips} round trips a row")
        window = AUTO_SPIN_S if spin_s is None else spin_s
        if window <= 0:
            raise click.BadParameter("--transport compares blocking with spinning: give a window > 0 (or auto)",
                                     param_hint="--spin-ms")
        report["transport"] = run_transport(particles, cameras, trips, window * 1e3, log=click.echo)
    elif end_to_end:
        if device.startswith("cuda") and has_cuda and device not in warp_devices:
            warp_devices.append(device)
        report = {"schema": "phalanx-bench/1", "mode": "end-to-end", "command": command,
                  **environment(warp_devices)}
        result = _end_to_end(size, cameras, particles, repeat, frames, device, workers, seq, spin_s, command,
                             trace_dir, overrides)
        report["end_to_end"] = [result.to_dict()]
    else:
        report = {"schema": "phalanx-bench/1", "mode": "kernels", "command": command,
                  **environment(warp_devices)}
        report["measurements"] = [m.to_dict() for m in _kernels(
            _ints(sizes, "--sizes"), _ints(batches, "--batches"), cameras, device_list, repeats,
            numpy_batch, opencv_batch, threads, command, overrides)]
    if json_out:
        _write_json(json_out, report)


def _write_json(path: str, report: dict) -> None:
    from pathlib import Path

    from common.atomic import atomic_write_bytes

    atomic_write_bytes(Path(path), (json.dumps(report, indent=1) + "\n").encode())
    click.echo(f"wrote {path}")


def _kernels(sizes, batches, cameras, devices, repeats, numpy_batch, opencv_batch, threads, command, kernel):
    from coordinator.bench.env import cpu_model
    from coordinator.bench.kernels import measure
    from coordinator.bench.scene import bench_scene

    backends = _backends(devices)
    click.echo(f"phalanx bench: {cpu_model()}; backends {', '.join(backends)}; {repeats} repeats")
    measurements = []
    for size in sizes:
        for batch in batches:
            scene = bench_scene(size, batch, cameras)
            for backend in backends:
                m = measure(backend, scene, repeats=repeats,
                            sub_batch=numpy_batch if backend == "numpy" else opencv_batch,
                            command=command, threads=threads, kernel=kernel)
                m.details["reproduce"] = " ".join([
                    f"phalanx bench --sizes {size} --batches {batch} --cameras {cameras} --repeats {repeats} "
                    f"--devices {'cuda' if backend == 'warp-cuda' else 'cpu'}",
                    *(shlex.quote(a) for a in kernel_arguments(kernel))])
                measurements.append(m)
                click.echo(f"  {size:>4} px {batch:>5} x {cameras} {backend:<17} "
                           f"{m.comparisons_per_second:>12,.0f} comparisons/s  "
                           f"({m.comparisons_per_cpu_second:,.0f} per CPU second)", err=True)
    click.echo(_table(measurements, backends))
    return measurements


def _end_to_end(size, cameras, particles, repeat, frames, device, workers, seq, spin_s, command, trace_dir,
                kernel):
    from coordinator.bench.e2e import run_end_to_end

    click.echo(f"phalanx bench --end-to-end: {cameras} cameras x {particles} particles x repeat {repeat}, "
               f"{size} px, {frames} frames, device {device}, "
               f"{f'{workers} local workers' if workers else 'in-process evaluator'}"
               f"{'' if not workers else ', spin auto' if spin_s is None else f', spin {spin_s * 1e3:g} ms'}")
    log = (lambda m: click.echo(m, err=True))
    r = run_end_to_end(size=size, cameras=cameras, particles=particles, repeat=repeat, frames=frames,
                       device=device, workers=workers, seq=seq, spin_s=spin_s, command=command,
                       trace_dir=trace_dir, kernel=kernel, log=log)
    if r.spin_ms is not None:
        click.echo(f"the coordinator spun {r.spin_ms:g} ms while results were due"
                   f"{' (--spin-ms auto)' if spin_s is None else ''}")
    click.echo(f"{r.frames} frames in {r.seconds:.2f} s: {r.frames_per_second:.2f} frames/s, "
               f"{r.comparisons / r.seconds:,.0f} comparisons/s; frame latency p50 {r.latency_p50_ms:.2f} ms, "
               f"p99 {r.latency_p99_ms:.2f} ms (silhouettes taken -> pose in the tracks file)")
    click.echo("one filter iteration, milliseconds:")
    for name, ms in r.breakdown_ms.items():
        nested = name.startswith("evaluate/")
        label = ("    " + name[len("evaluate/"):]) if nested else ("  " + name)
        click.echo(f"{label:<56} {ms:>9.2f}")
    return r
