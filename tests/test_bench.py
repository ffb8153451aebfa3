"""`phalanx bench` runs, reports what it measured, and its yardstick is the right one.

No timing is asserted anywhere: benchmarks are commands, not tests.
"""
from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner

from common.primitives import pose_primitives
from common.render import reference_distances
from coordinator.cli.bench import bench
from coordinator.bench.e2e import TimedEvaluator, breakdown
from coordinator.bench.scene import bench_scene
from coordinator.bench.opencv_pipeline import opencv_distances, rasterize

MEASUREMENT_KEYS = {"backend", "device", "device_name", "size", "batch", "cameras", "evaluated", "repeats",
                    "seconds", "cpu_seconds", "command", "details", "comparisons_per_second",
                    "comparisons_per_cpu_second"}


def test_quick_kernel_bench_writes_complete_json(tmp_path) -> None:
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(bench, ["--quick", "--devices", "cpu", "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "ratio to the OpenCV pipeline" in result.output
    report = json.loads(out.read_text())
    assert report["schema"] == "phalanx-bench/1" and report["mode"] == "kernels"
    for key in ("date", "cpu_model", "warp_version", "devices", "command", "load_average"):
        assert report[key], key
    assert report["devices"]["cpu"]
    backends = [m["backend"] for m in report["measurements"]]
    assert backends == ["numpy", "opencv", "warp-cpu", "warp-cpu-threads"]
    for m in report["measurements"]:
        assert MEASUREMENT_KEYS <= set(m), MEASUREMENT_KEYS - set(m)
        assert (m["size"], m["batch"], m["cameras"], m["repeats"]) == (64, 16, 5, 1)
        assert len(m["seconds"]) == 1 and m["comparisons_per_second"] > 0
        assert m["details"]["reproduce"].startswith("phalanx bench --sizes 64 --batches 16")
    by = {m["backend"]: m for m in report["measurements"]}
    # the slow backends say they were timed on a sub-batch
    assert by["numpy"]["evaluated"] == 2 < by["numpy"]["batch"]
    assert by["warp-cpu"]["evaluated"] == 16
    assert by["warp-cpu"]["details"]["block_dim"] >= 1


def test_quick_end_to_end_reports_a_breakdown(tmp_path) -> None:
    out = tmp_path / "e2e.json"
    result = CliRunner().invoke(bench, ["--quick", "--end-to-end", "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert "frames/s" in result.output and "filter step" in result.output
    (run,) = json.loads(out.read_text())["end_to_end"]
    assert run["frames"] == 2 and run["iterations"] == 4 and run["workers"] == 0 and run["spin_ms"] is None
    # one frame after the first: its latency is both percentiles, within the run
    assert 0 < run["latency_p50_ms"] == run["latency_p99_ms"] < run["seconds"] * 1e3
    assert "frame latency p50" in result.output
    rows = run["breakdown_ms"]
    assert {"evaluate", "evaluate/kernel", "evaluate/call overhead", "total"} <= set(rows)
    parts = sum(v for k, v in rows.items() if not k.startswith("evaluate"))
    parts -= rows["total"]
    # the top-level rows add up to the total by construction (the last is the remainder)
    assert np.isclose(rows["evaluate"] + parts, rows["total"])


def test_end_to_end_through_a_worker_splits_worker_time_from_transport(tmp_path) -> None:
    out = tmp_path / "e2e.json"
    result = CliRunner().invoke(bench, ["--quick", "--end-to-end", "--workers", "1", "--json", str(out)])
    assert result.exit_code == 0, result.output
    (run,) = json.loads(out.read_text())["end_to_end"]
    rows = run["breakdown_ms"]
    worker = rows["evaluate/workers' evaluation (slowest worker)"]
    transport = rows["evaluate/transport, coordination and waiting"]
    # the worker computes for a while every iteration, and the two parts make up evaluate
    assert 0.0 < worker < rows["evaluate"] and transport > 0.0
    assert np.isclose(worker + transport, rows["evaluate"])
    # "auto" over a CPU worker: the coordinator did not spin, and the report says so
    assert run["spin_ms"] == 0.0 and "spun 0 ms while results were due (--spin-ms auto)" in result.output


class _FakeRemote:
    """An evaluator that reports transport and waiting phases, as a distributed one would."""

    num_cameras = 2

    def __init__(self) -> None:
        self.phases = {"transport": 0.0, "waiting": 0.0}

    def phase_seconds(self) -> dict[str, float]:
        return dict(self.phases)

    def set_frame(self, frame, silhouettes) -> None:
        pass

    def evaluate(self, poses):
        self.phases["transport"] += 0.002 * len(poses)
        self.phases["waiting"] += 0.001 * len(poses)
        return np.zeros((2, len(poses)))


def test_breakdown_takes_any_evaluators_phases() -> None:
    fake = _FakeRemote()
    timed = TimedEvaluator(fake, particles=4)
    timed.set_frame(0, None)
    for _ in range(3):
        timed.evaluate(np.zeros((4, 27)))
    timed.evaluate(np.zeros((1, 27)))  # the estimate: not a filter iteration
    rows = breakdown(timed, total_seconds=1.0, frames=1, iterations=3, filter_seconds=0.0)
    assert np.isclose(rows["evaluate/transport"], 8.0)  # 2 ms x 4 poses, per iteration
    assert np.isclose(rows["evaluate/waiting"], 4.0)
    assert timed.num_cameras == 2


def test_opencv_pipeline_tracks_the_reference() -> None:
    scene = bench_scene(96, 24, num_cameras=3, seed=3)
    prims = pose_primitives(scene.poses.astype(np.float64), scene.shape, scene.cameras)
    expected = reference_distances(prims.caps, prims.polys, prims.poly_r, scene.sils)
    got = opencv_distances(prims.caps, prims.polys, prims.poly_r, scene.sils)
    assert got.shape == expected.shape == (3, 24)
    # rasterisation moves the boundary by about a pixel: close, never equal
    assert np.corrcoef(got.ravel(), expected.ravel())[0, 1] > 0.97
    assert np.median(np.abs(got - expected) / expected) < 0.1
    # the rendered areas agree to within a boundary's width
    rendered = rasterize(prims.caps[0, 0], prims.polys[0, 0], prims.poly_r[0, 0], (96, 96)).astype(bool)
    from common.render import render_sdf

    exact = render_sdf(prims.caps[0, 0], prims.polys[0, 0], prims.poly_r[0, 0], (96, 96)) < 0
    assert abs(int(rendered.sum()) - int(exact.sum())) < 0.15 * exact.sum()
    assert (rendered & exact).sum() > 0.85 * exact.sum()


def _bench_report(tmp_path, args: list[str]) -> dict:
    """Run ``phalanx bench ARGS --json F`` and return what it wrote to F."""
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(bench, [*args, "--json", str(out)])
    assert result.exit_code == 0, result.output
    return json.loads(out.read_text())


def test_transport_bench_times_real_round_trips(tmp_path) -> None:
    report = _bench_report(tmp_path, ["--transport", "--quick", "--particles", "64", "--cameras", "3"])
    assert report["mode"] == "transport"
    rows = report["transport"]["round_trips"]
    assert [(r["raw"], r["work_ms"] > 0, r["transport"], r["spin_ms"] > 0) for r in rows] == [
        (False, w, t, s) for w in (False, True) for t in ("tcp", "ipc") for s in (False, True)] + [
        (True, w, t, False) for w in (False, True) for t in ("tcp", "ipc")]
    # the bytes of an EVAL of 64 poses and its RESULT for 3 cameras: the header and the arrays
    from common.protocol import Eval, Result, encode

    sizes = [sum(memoryview(f).nbytes for f in encode(m, "bench")) for m in (
        Eval(1, 0, (0, 1, 2), 0, np.zeros((64, 27), np.float32)),
        Result(1, 0, (0, 1, 2), 0, np.zeros((3, 64), np.float32)))]
    assert sizes[0] > 64 * 27 * 4 and sizes[1] > 3 * 64 * 4
    for r in rows:
        assert r["poses"] == 64 and r["cameras"] == 3 and r["round_trips"] == 30
        assert [r["bytes_out"], r["bytes_back"]] == sizes
        assert 0 < r["p10_us"] <= r["median_us"] <= r["p90_us"]
        if not r["raw"]:  # a round trip through another process costs more than the codec alone
            assert r["median_us"] > report["transport"]["codec_us"] > 0
    assert CliRunner().invoke(bench, ["--transport", "--end-to-end"]).exit_code != 0
    zero = CliRunner().invoke(bench, ["--transport", "--spin-ms", "0"])
    assert zero.exit_code != 0 and "window > 0" in zero.output


def test_filter_bench_times_each_model_without_the_evaluators_wait(tmp_path) -> None:
    report = _bench_report(tmp_path, ["--filter", "--quick", "--busy-ms", "50", "--cameras", "3"])
    assert report["mode"] == "filter"
    rows = report["filter"]
    assert [r["model"] for r in rows] == ["simple", "constrained", "motion"]
    for r in rows:
        assert (r["particles"], r["repeat"], r["cameras"], r["frames"], r["trials"]) == (64, 2, 3, 2, 1)
        assert 0 < r["min_us"] <= r["median_us"] <= r["max_us"]
        # the stand-in sleeps 50 ms a batch: were its wait counted, an iteration would be above 50,000 us
        assert r["median_us"] < 50_000
    both = CliRunner().invoke(bench, ["--filter", "--transport"])
    assert both.exit_code != 0 and "modes" in both.output


def test_filter_bench_stand_in_answers_every_batch_of_the_filter() -> None:
    from coordinator.bench.filter import StandIn, run_filter

    calls = []
    rows = run_filter(32, 3, 2, 4, 2, 0.0, models=("constrained",), log=calls.append)
    assert len(rows) == 1 and len(calls) == 1 and "constrained" in calls[0]
    s = StandIn(4, 16, 0.0)
    d = s.evaluate(np.zeros((10, 27), dtype=np.float32))
    assert d.shape == (4, 10) and s.batches == 1 and np.all(d >= 20.0)
    try:
        run_filter(8, 1, 1, 2, 1, 0.0, models=("kalman",))
    except ValueError as exc:
        assert "kalman" in str(exc) and "motion" in str(exc)
    else:
        raise AssertionError("an unknown model was accepted")


def test_fuzz_bench_sends_its_messages_and_finds_the_targets_well(tmp_path) -> None:
    """A few hundred fuzzed messages at a live coordinator and a live worker: each
    probe answered, neither process died, and the messages reached the decoders'
    checks (their ERROR codes came back)."""
    out = tmp_path / "fuzz.json"
    result = CliRunner().invoke(bench, ["--fuzz", "300", "--probe-every", "100", "--json", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["mode"] == "fuzz"
    by = {r["target"]: r for r in report["fuzz"]}
    assert set(by) == {"coordinator", "worker"}
    for target, r in by.items():
        assert r["sent"] == 300 and r["ok"], (target, r["notes"])
        assert (r["crashes"], r["hangs"], r["wrong_answers"]) == (0, 0, 0), target
        assert r["probes"] == 4 and r["rss_start_mib"] > 0 and r["rss_end_mib"] > 0, target
        codes = {k for k in r["replies"] if k.startswith("ERROR ")}
        assert {"ERROR garbage", "ERROR truncated", "ERROR field"} <= codes, (target, codes)
        assert set(r["mutations"]) == {"truncate", "bit flips", "field", "payload", "frames", "splice", "random"}
    assert by["worker"]["replies"]["PONG"] >= 4 and by["coordinator"]["replies"]["CONFIGURE"] >= 4


def test_fuzz_never_sends_a_worker_what_ends_it_by_design() -> None:
    from common.protocol import Bye, Error, Ping, encode
    from coordinator.bench.fuzz import worker_ending

    assert worker_ending(encode(Bye("x"), "s"))
    assert worker_ending(encode(Error("refused", "x"), "s"))
    assert worker_ending(encode(Error("version", "x"), "s", version=2))
    assert not worker_ending(encode(Error("state", "x"), "s"))
    assert not worker_ending(encode(Ping(1), "s")) and not worker_ending([b"\xc1"])
