"""The Slurm job script's syntax and parameter handling, without Slurm.

The script's PHALANX_DRY_RUN=1 mode prints the srun command lines it would
run; these tests parse them. The real sbatch run is .ci/slurm-test.sh.
"""
from __future__ import annotations

import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "deploy" / "slurm" / "phalanx-track.sbatch"
LAUNCH = Path(__file__).resolve().parents[1] / "deploy" / "local" / "launch.sh"
BIN = "/opt/phalanx/bin/phalanx"
ADDRESS = "tcp://node7:23456"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def run_script(tmp_path: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "PHALANX_"))}
    base.update(PHALANX_DRY_RUN="1", PHALANX_BIN=BIN, PHALANX_DRY_RUN_ADDRESS=ADDRESS,
                SLURM_SUBMIT_DIR=str(tmp_path))
    base.update(env)
    return subprocess.run(["bash", str(SCRIPT), *args], env=base, cwd=tmp_path,
                          capture_output=True, text=True, timeout=30)


def steps(tmp_path: Path, *args: str, **env: str) -> tuple[list[str], list[list[str]]]:
    """(coordinator argv, [worker argv...]) from a dry run that must succeed."""
    proc = run_script(tmp_path, *args, **env)
    assert proc.returncode == 0, proc.stderr
    lines = [shlex.split(line) for line in proc.stdout.splitlines() if line and not line.startswith("#")]
    assert all(line[0] == "srun" for line in lines), proc.stdout
    coordinators = [line for line in lines if line[line.index(BIN) + 1] == "coordinator"]
    workers = [line for line in lines if line[line.index(BIN) + 1] == "worker"]
    assert len(coordinators) == 1 and len(coordinators) + len(workers) == len(lines), proc.stdout
    return coordinators[0], workers


def value(argv: list[str], flag: str) -> str:
    """The value of `flag V` or `flag=V` in argv."""
    for i, word in enumerate(argv):
        if word == flag:
            return argv[i + 1]
        if word.startswith(flag + "="):
            return word.split("=", 1)[1]
    raise AssertionError(f"{flag} not in {argv}")


def srun_part(argv: list[str]) -> list[str]:
    return argv[: argv.index(BIN)]


@pytest.fixture
def seq(tmp_path: Path) -> Path:
    d = tmp_path / "seq"
    d.mkdir()
    return d


@pytest.mark.parametrize("path", [SCRIPT, LAUNCH], ids=lambda p: p.name)
def test_syntax(path: Path):
    assert path.is_file()
    subprocess.run(["bash", "-n", str(path)], check=True)


def test_cpu_workers_get_the_coordinators_address(tmp_path, seq):
    coord, workers = steps(tmp_path, "seq", "--model", "constrained", "--particles", "32",
                           SLURM_JOB_ID="12345", SLURM_NTASKS="4", PHALANX_WORKERS="3")
    after = coord[coord.index(BIN) + 1:]
    assert after[:2] == ["coordinator", str(seq)]
    assert value(coord, "--listen") == "tcp://*:0"  # any free port; the address file tells the workers
    assert value(coord, "--expect-workers") == "3"
    run_dir = tmp_path / "phalanx-12345"
    assert value(coord, "--address-file") == str(run_dir / "coordinator.address")
    assert value(coord, "--out") == str(run_dir / "tracks.npz")
    # it listens on every interface, so only holders of the job's own keys may join
    assert value(coord, "--auth-dir") == str(run_dir / "keys")
    assert after[-4:] == ["--model", "constrained", "--particles", "32"]
    assert "--exact" in srun_part(coord) and value(srun_part(coord), "--gres") == "none"

    assert len(workers) == 3
    for i, w in enumerate(workers):
        s = srun_part(w)
        assert "--exact" in s and value(s, "--ntasks") == "1" and value(s, "--nodes") == "1"
        assert value(s, "--gres") == "none"
        assert value(s, "--output") == str(run_dir / f"worker-{i:02d}.log")
        assert value(w, "--connect") == ADDRESS
        assert value(w, "--device") == "cpu"
        assert value(w, "--auth-dir") == str(run_dir / "keys")


def test_default_worker_count_leaves_one_task_for_the_coordinator(tmp_path, seq):
    coord, workers = steps(tmp_path, "seq", SLURM_JOB_ID="7", SLURM_NTASKS="5")
    assert len(workers) == 4 and value(coord, "--expect-workers") == "4"


def test_cuda_gres_binds_one_gpu_per_worker_step(tmp_path, seq):
    coord, workers = steps(tmp_path, "seq", SLURM_JOB_ID="7", SLURM_NTASKS="9", SLURM_JOB_NUM_NODES="2",
                           SLURM_GPUS_ON_NODE="4", PHALANX_DEVICE="cuda")
    assert len(workers) == 8  # one per GPU: 4 per node x 2 nodes
    assert value(srun_part(coord), "--gres") == "none"  # the coordinator holds no GPU
    for w in workers:
        assert value(srun_part(w), "--gres") == "gpu:1"
        assert value(w, "--device") == "cuda:0"  # the step's only visible GPU


def test_cuda_index_binding_spreads_workers_over_the_node_gpus(tmp_path, seq):
    _, workers = steps(tmp_path, "seq", SLURM_JOB_ID="7", SLURM_NTASKS="4", PHALANX_DEVICE="cuda",
                       PHALANX_GPU_BIND="index", PHALANX_GPUS_PER_NODE="2")
    assert [value(w, "--device") for w in workers] == ["cuda:0", "cuda:1", "cuda:0"]
    assert all(value(srun_part(w), "--gres") == "none" for w in workers)


def test_parameters_reach_the_commands(tmp_path, seq):
    coord, workers = steps(tmp_path, str(seq), SLURM_JOB_ID="7", SLURM_NTASKS="3", SLURM_CPUS_PER_TASK="4",
                           PHALANX_CAMERAS="cam_0,cam_1", PHALANX_PORT="31000", PHALANX_RUN_DIR="runs/a",
                           PHALANX_WORKER_ARGS="--name w --verbose")
    assert value(coord, "--cameras") == "cam_0,cam_1"
    assert value(coord, "--listen") == "tcp://*:31000"
    assert value(coord, "--address-file") == str(tmp_path / "runs" / "a" / "coordinator.address")
    for argv in [coord, *workers]:
        assert value(srun_part(argv), "--cpus-per-task") == "4"
        assert value(srun_part(argv), "--mem") == "0"
    assert all(w[-3:] == ["--name", "w", "--verbose"] for w in workers)


def test_sequence_from_the_environment(tmp_path, seq):
    coord, _ = steps(tmp_path, "--seed", "3", SLURM_JOB_ID="7", SLURM_NTASKS="2", PHALANX_SEQ=str(seq))
    assert coord[coord.index(BIN) + 1:][:2] == ["coordinator", str(seq)]
    assert coord[-2:] == ["--seed", "3"]


@pytest.mark.parametrize(
    "args, env, message",
    [
        (["seq"], {"SLURM_NTASKS": "3", "PHALANX_WORKERS": "3"}, "need 4 tasks but the allocation has 3"),
        (["seq"], {"SLURM_NTASKS": "1"}, "need at least one worker"),
        (["missing"], {"SLURM_NTASKS": "3"}, "does not exist"),
        ([], {"SLURM_NTASKS": "3"}, "no sequence"),
        (["seq"], {"SLURM_NTASKS": "3", "PHALANX_DEVICE": "gpu"}, "PHALANX_DEVICE must be cpu or cuda"),
        (["seq"], {"SLURM_NTASKS": "3", "PHALANX_PORT": "70000"}, "PHALANX_PORT must be a TCP port"),
        (["seq"], {"SLURM_NTASKS": "3", "PHALANX_DEVICE": "cuda", "PHALANX_GPU_BIND": "index",
                   "SLURM_JOB_NUM_NODES": "2", "PHALANX_GPUS_PER_NODE": "2"}, "one node"),
        (["seq"], {"SLURM_NTASKS": "3", "PHALANX_DRY_RUN": "0"}, "not inside a Slurm job"),
    ],
)
def test_bad_parameters_fail_clearly(tmp_path, seq, args, env, message):
    proc = run_script(tmp_path, *args, **({"SLURM_JOB_ID": "7"} if "PHALANX_DRY_RUN" not in env else {}), **env)
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr
    assert "srun" not in proc.stdout


def test_the_job_makes_keys_of_its_own(tmp_path, seq):
    proc = run_script(tmp_path, "seq", SLURM_JOB_ID="12345", SLURM_NTASKS="3")
    assert proc.returncode == 0, proc.stderr
    keys = tmp_path / "phalanx-12345" / "keys"
    assert f"# make the CURVE keys of this job: {BIN} keys {keys}" in proc.stdout.splitlines()


def test_launch_script_runs_a_keyed_session_on_loopback(tmp_path):
    """deploy/local/launch.sh for real: the run's own keys, 127.0.0.1, two CPU workers."""
    import sys

    from common.tracks import load_tracks
    from coordinator.synthesis.synth import SynthSettings, synthesize

    root = Path(__file__).resolve().parents[1]
    seq = tmp_path / "seq"
    synthesize(seq, SynthSettings(transitions=6, frames_per_transition=3, num_cameras=2, image_size=32, seed=5),
               progress=False)
    wrapper = tmp_path / "phalanx"
    wrapper.write_text(f'#!/bin/sh\nPYTHONPATH={shlex.quote(str(root))} exec {shlex.quote(sys.executable)} '
                       f'-m coordinator.cli "$@"\n')
    wrapper.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "PHALANX_"))}
    env.update(PHALANX_BIN=str(wrapper), PHALANX_WORKERS="2", PHALANX_RUN_DIR=str(tmp_path / "run"))
    proc = subprocess.run(["bash", str(LAUNCH), str(seq), "--model", "constrained", "--particles", "8",
                           "--repeat", "1", "--max-frames", "2", "--init", "truth"],
                          env=env, cwd=tmp_path, capture_output=True, text=True, timeout=240)
    run = tmp_path / "run"
    log = (run / "coordinator.log").read_text()
    assert proc.returncode == 0, proc.stderr + log
    assert "CURVE" in log and "listening on tcp://127.0.0.1:" in log
    assert (run / "coordinator.address").read_text().startswith("tcp://127.0.0.1:")
    assert (run / "keys" / "server.key_secret").stat().st_mode & 0o077 == 0
    t = load_tracks(run / "tracks.npz")
    assert t.complete and len(t) == 2 and t.cameras_used.all()
