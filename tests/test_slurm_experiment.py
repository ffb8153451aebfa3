"""deploy/slurm/experiment.sbatch without Slurm: its PHALANX_DRY_RUN=1 mode prints the sbatch and
phalanx commands it would run. The real job array runs in .ci/slurm-test.sh."""
from __future__ import annotations

import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "deploy" / "slurm" / "experiment.sbatch"
BIN = "/opt/phalanx/bin/phalanx"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def run_script(cwd: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "PHALANX_"))}
    base.update(PHALANX_DRY_RUN="1", PHALANX_BIN=BIN)
    base.update(env)
    return subprocess.run(["bash", str(SCRIPT), *args], env=base, cwd=cwd, capture_output=True, text=True,
                          timeout=30)


def value(argv: list[str], flag: str) -> str:
    for word in argv:
        if word.startswith(flag + "="):
            return word.split("=", 1)[1]
    raise AssertionError(f"{flag} not in {argv}")


def submissions(cwd: Path, *args: str, **env: str) -> list[list[str]]:
    proc = run_script(cwd, *args, **env)
    assert proc.returncode == 0, proc.stderr
    jobs = [shlex.split(line) for line in proc.stderr.splitlines() if line.startswith("sbatch ")]
    assert len(jobs) == 3, proc.stderr
    assert proc.stdout.split() == ["1000", "1001", "1002"]
    return jobs


@pytest.fixture
def spec(tmp_path: Path) -> Path:
    p = tmp_path / "spec.toml"
    p.write_text("test = \"a\"\n[takes.a]\n")
    return p


def test_syntax():
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)


def test_prepare_then_an_array_then_the_summary(tmp_path, spec):
    prep, array, summary = submissions(tmp_path, "spec.toml", "runs/e", "--quick", "--device", "cuda",
                                       PHALANX_DRY_RUN_TRIALS="100", PHALANX_TRIALS_PER_TASK="31",
                                       PHALANX_SBATCH_ARGS="--time=01:00:00 --gres=gpu:1")
    d = tmp_path / "runs" / "e"
    tail = lambda argv: argv[argv.index(str(SCRIPT)) + 1:]  # noqa: E731
    assert tail(prep) == ["prepare", str(spec), str(d), "--quick", "--device", "cuda"]
    # ceil(100 / 31) = 4 tasks, after the data are ready
    assert value(array, "--array") == "0-3" and value(array, "--dependency") == "afterok:1000"
    assert tail(array) == ["trials", str(spec), str(d), "4", "--quick", "--device", "cuda"]
    assert value(summary, "--dependency") == "afterany:1001"  # a summary also of a partly failed array
    assert tail(summary) == ["summarize", str(spec), str(d)]
    for job in (prep, array, summary):
        assert "--time=01:00:00" in job and "--gres=gpu:1" in job and "--parsable" in job
        assert f"PHALANX_BIN={BIN}" in value(job, "--export")
        assert value(job, "--output").startswith(str(d / "slurm") + "/")


def test_task_count_limits(tmp_path, spec):
    _, array, _ = submissions(tmp_path, str(spec), "d", PHALANX_DRY_RUN_TRIALS="5000", PHALANX_MAX_TASKS="64",
                              PHALANX_ARRAY_LIMIT="8")
    assert value(array, "--array") == "0-63%8"
    _, array, _ = submissions(tmp_path, str(spec), "d", PHALANX_DRY_RUN_TRIALS="6", PHALANX_TRIALS_PER_TASK="2")
    assert value(array, "--array") == "0-2"


def test_an_array_task_runs_its_chunk(tmp_path, spec):
    proc = run_script(tmp_path, "trials", str(spec), "/shared/e", "12", "--jobs", "2", SLURM_JOB_ID="9",
                      SLURM_ARRAY_TASK_ID="5")
    assert proc.returncode == 0, proc.stderr
    assert shlex.split(proc.stdout) == [BIN, "experiment", "run", str(spec), "--out", "/shared/e", "--chunk", "5/12",
                                        "--jobs", "2"]
    proc = run_script(tmp_path, "summarize", str(spec), "/shared/e", SLURM_JOB_ID="9")
    assert shlex.split(proc.stdout) == [BIN, "experiment", "summarize", "/shared/e"]


@pytest.mark.parametrize("args, env, message", [
    (["spec.toml", "d"], {"SLURM_JOB_ID": "7", "PHALANX_DRY_RUN": "0"}, "not with sbatch"),
    (["missing.toml", "d"], {"PHALANX_DRY_RUN_TRIALS": "3"}, "does not exist"),
    (["spec.toml"], {}, "usage"),
    (["trials", "spec.toml", "d", "4"], {"SLURM_JOB_ID": "7"}, "not an array task"),
    (["spec.toml", "d"], {"PHALANX_DRY_RUN_TRIALS": "3", "PHALANX_TRIALS_PER_TASK": "0"}, "PHALANX_TRIALS_PER_TASK"),
    (["spec.toml", "d"], {"PHALANX_DRY_RUN_TRIALS": "0"}, "no trials"),
])
def test_bad_parameters_fail_clearly(tmp_path, spec, args, env, message):
    proc = run_script(tmp_path, *args, **env)
    assert proc.returncode != 0 and message in proc.stderr, proc.stderr
    assert not any(line.startswith("sbatch ") for line in proc.stderr.splitlines())
