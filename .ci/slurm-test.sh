#!/usr/bin/env bash
# CI: run deploy/slurm/phalanx-track.sbatch under a real one-node Slurm
# cluster with CPU workers and check the tracks file it writes; then submit
# experiments/table_4_2.toml --quick through deploy/slurm/experiment.sbatch
# (prepare, a job array, the summary) and check that its trials give the
# numbers a local run gives.
#
# Runs as root inside the project's venv (phalanx installed). Installs
# Debian's Slurm and MUNGE when missing, then starts private daemons: their
# own MUNGE key and socket, high ports, and every state/spool/log path under
# one work directory, so nothing on the host is touched and a rerun starts
# clean. Any failure exits non-zero and prints the logs that explain it.
#
# Environment (all optional):
#   PHALANX_BIN               phalanx executable (default: `phalanx` on PATH)
#   PHALANX_SLURM_CI_DIR      work directory (default /tmp/phalanx-slurm-ci)
#   PHALANX_SLURM_CI_PORT     slurmctld port; slurmd uses the next (default 46817)
#   PHALANX_SLURM_CI_WORKERS  CPU worker steps (default 2)
#   PHALANX_SLURM_CI_KEEP=1   leave the daemons running afterwards (for debugging)
set -euo pipefail

repo="$(cd "$(dirname "$0")/.." && pwd)"
work="${PHALANX_SLURM_CI_DIR:-/tmp/phalanx-slurm-ci}"
ctld_port="${PHALANX_SLURM_CI_PORT:-46817}"
slurmd_port=$((ctld_port + 1))
workers="${PHALANX_SLURM_CI_WORKERS:-2}"
job_script="$repo/deploy/slurm/phalanx-track.sbatch"

say() { printf '\n== slurm-test: %s\n' "$*" >&2; }
fail() { printf '\nslurm-test: FAILED: %s\n' "$*" >&2; exit 1; }

[[ "$(id -u)" -eq 0 ]] || fail "must run as root (installs packages, runs the Slurm daemons as SlurmUser=root)"
[[ -f "$job_script" ]] || fail "job script $job_script is missing"

phalanx_bin="${PHALANX_BIN:-$(command -v phalanx || true)}"
[[ -n "$phalanx_bin" && -x "$phalanx_bin" ]] || fail "phalanx is not on PATH (activate the venv after pip install -e .) and PHALANX_BIN is unset"
python_bin="$(command -v python || command -v python3)"
# The job needs both halves of the service; without them the sbatch run could only fail later, and less clearly.
for sub in coordinator worker experiment; do
    "$phalanx_bin" "$sub" --help >/dev/null 2>&1 \
        || fail "'$phalanx_bin $sub --help' fails: this phalanx has no '$sub' command, so the Slurm job cannot run"
done

# --- packages ------------------------------------------------------------------

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null \
    || ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
    say "installing Slurm and MUNGE from Debian"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q >/dev/null || fail "apt-get update failed"
    apt-get install -y -q --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null \
        || fail "apt-get install slurmctld slurmd slurm-client munge failed"
fi
for tool in slurmctld slurmd sbatch sinfo scontrol munged mungekey; do
    command -v "$tool" >/dev/null || fail "$tool is not installed"
done

# --- a private cluster -----------------------------------------------------------

stop_daemons() {
    # Only the processes this script started, by the pids they recorded; jobs
    # first, since their slurmstepd processes would outlive slurmd.
    local f pid
    if [[ -s "$work/slurmctld.pid" ]] && kill -0 "$(cat "$work/slurmctld.pid")" 2>/dev/null; then
        SLURM_CONF="$work/slurm.conf" scancel --quiet --user=root 2>/dev/null || true
        for _ in $(seq 30); do
            [[ -z "$(SLURM_CONF="$work/slurm.conf" squeue -h -o %i 2>/dev/null)" ]] && break
            sleep 1
        done
    fi
    for f in "$work/slurmd.pid" "$work/slurmctld.pid" "$work/munged.pid"; do
        [[ -s "$f" ]] || continue
        pid="$(cat "$f")"
        if [[ "$pid" =~ ^[0-9]+$ ]] && kill -0 "$pid" 2>/dev/null; then
            kill -TERM "$pid" 2>/dev/null || true
            for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
            kill -0 "$pid" 2>/dev/null && kill -KILL "$pid" 2>/dev/null
        fi
        rm -f "$f"
    done
}

show_logs() {
    local f
    for f in "$work"/log/*.log "$work"/run/*.log; do
        [[ -f "$f" ]] || continue
        printf '\n----- %s (last 60 lines) -----\n' "$f" >&2
        tail -n 60 "$f" >&2
    done
}

on_exit() {
    local rc=$?
    if [[ $rc -ne 0 ]]; then show_logs; fi
    if [[ "${PHALANX_SLURM_CI_KEEP:-0}" == 1 ]]; then
        say "leaving the daemons running (SLURM_CONF=$work/slurm.conf)"
    else
        stop_daemons
    fi
    exit $rc
}

# A run killed before its trap fired leaves daemons holding the ports.
stop_daemons
rm -rf "$work"
mkdir -p "$work"/{munge,state,spool,log,run}
chmod 700 "$work" "$work/munge"
trap on_exit EXIT

host="$(hostname -s)"
ncpu="$(nproc)"
# One coordinator and the workers each hold a CPU. A 2-core CI machine still
# runs two workers: config_overrides lets slurmd advertise the configured CPUs
# (these processes are mostly idle, waiting on each other).
cpus=$((workers + 1 > ncpu ? workers + 1 : ncpu))

say "starting munged (private key and socket)"
mungekey --create --keyfile="$work/munge/munge.key" --force >/dev/null 2>&1 \
    || dd if=/dev/urandom of="$work/munge/munge.key" bs=1024 count=1 status=none
chmod 600 "$work/munge/munge.key"
munged --force --key-file="$work/munge/munge.key" --socket="$work/munge/munge.socket" \
    --pid-file="$work/munged.pid" --log-file="$work/log/munged.log" --seed-file="$work/munge/munged.seed" \
    || fail "munged did not start"

cat >"$work/slurm.conf" <<EOF
ClusterName=phalanxci
SlurmctldHost=${host}(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort=${ctld_port}
SlurmdPort=${slurmd_port}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=${work}/munge/munge.socket
StateSaveLocation=${work}/state
SlurmdSpoolDir=${work}/spool
SlurmctldPidFile=${work}/slurmctld.pid
SlurmdPidFile=${work}/slurmd.pid
SlurmctldLogFile=${work}/log/slurmctld.log
SlurmdLogFile=${work}/log/slurmd.log
# Containers: no cgroup hierarchy to manage, so no cgroup.conf either.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmdParameters=config_overrides
SchedulerType=sched/backfill
MpiDefault=none
ReturnToService=2
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SlurmctldTimeout=60
SlurmdTimeout=60
InactiveLimit=0
KillWait=10
NodeName=${host} NodeAddr=127.0.0.1 CPUs=${cpus} RealMemory=2000 State=UNKNOWN
PartitionName=ci Nodes=${host} Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF="$work/slurm.conf"

say "starting slurmctld and slurmd ($cpus CPUs on $host, ports $ctld_port/$slurmd_port)"
slurmctld -f "$SLURM_CONF" || fail "slurmctld did not start"
slurmd -f "$SLURM_CONF" || fail "slurmd did not start"

state=""
for _ in $(seq 60); do
    state="$(sinfo -h -n "$host" -o '%T' 2>/dev/null || true)"
    [[ "$state" == idle ]] && break
    sleep 1
done
[[ "$state" == idle ]] || fail "node $host is '${state:-unreachable}' after 60s, not idle"
say "node $host idle"

# --- the job ------------------------------------------------------------------------

say "synthesising a short sequence"
seq_dir="$work/seq"
"$phalanx_bin" synth "$seq_dir" --transitions 6 --frames-per-transition 6 --cameras 2 --size 48 --seed 0 >&2 \
    || fail "phalanx synth failed"

say "sbatch --wait: coordinator + $workers CPU workers"
out="$work/run/tracks.npz"
rc=0
# The job script inherits this environment (sbatch --export=ALL), PATH included.
PHALANX_BIN="$phalanx_bin" PHALANX_DEVICE=cpu PHALANX_WORKERS="$workers" \
    PHALANX_RUN_DIR="$work/run" PHALANX_OUT="$out" PHALANX_WORKER_GRACE=30 \
    timeout 540 sbatch --wait --ntasks=$((workers + 1)) --cpus-per-task=1 --time=8 \
        --chdir="$work" --output="$work/job.out" \
        "$job_script" "$seq_dir" --model constrained --particles 32 --repeat 1 --seed 0 \
    || rc=$?
printf '\n----- job output -----\n' >&2
cat "$work/job.out" >&2 || true
[[ $rc -eq 0 ]] || fail "sbatch --wait exited $rc"

say "checking $out"
for ((i = 0; i < workers; i++)); do
    log="$(printf '%s/run/worker-%02d.log' "$work" "$i")"
    [[ -f "$log" ]] || fail "worker step $i left no log at $log (did it start?)"
done
"$python_bin" - "$out" "$seq_dir" <<'EOF' || fail "the tracks file $out does not hold the whole run"
import sys

import numpy as np

from common.sequence import Sequence
from common.tracks import load_tracks

out, seq_dir = sys.argv[1], sys.argv[2]
t = load_tracks(out)
with Sequence.open(seq_dir) as seq:
    expected = np.asarray(seq.frames)
problems = []
if not t.complete:
    problems.append("the tracks file is not marked complete")
if len(t) != len(expected) or not np.array_equal(np.sort(t.frames), np.sort(expected)):
    problems.append(f"tracked frames {t.frames.tolist()} != sequence frames {expected.tolist()}")
if not np.isfinite(t.poses).all():
    problems.append("non-finite poses")
if t.cameras_used.size == 0 or not t.cameras_used.all():
    missing = [int(f) for f, row in zip(t.frames, t.cameras_used) if not row.all()]
    problems.append(f"frames without every camera (a worker was lost?): {missing}")
if problems:
    sys.exit("tracks check failed: " + "; ".join(problems))
print(f"ok: {len(t)} frames, complete, cameras {list(t.camera_names)} in every frame")
EOF

# --- the experiment job array ---------------------------------------------------------

say "experiment.sbatch: experiments/table_4_2.toml --quick as prepare + a job array of 2 trials a task + summary"
exp_dir="$work/run/experiment"
exp_spec="$repo/experiments/table_4_2.toml"
ids="$(cd "$work" && PHALANX_BIN="$phalanx_bin" PHALANX_TRIALS_PER_TASK=2 PHALANX_SBATCH_ARGS="--time=10" \
    bash "$repo/deploy/slurm/experiment.sbatch" "$exp_spec" "$exp_dir" --quick)" \
    || fail "experiment.sbatch could not submit the jobs"
read -r prep_id array_id summary_id <<<"$ids"
for _ in $(seq 600); do
    [[ -z "$(squeue -h -j "$prep_id,$array_id,$summary_id" -o %i 2>/dev/null)" ]] && break
    sleep 1
done
for f in "$exp_dir"/slurm/*.out; do
    printf '\n----- %s -----\n' "$f" >&2
    tail -n 20 "$f" >&2
done
[[ -z "$(squeue -h -j "$prep_id,$array_id,$summary_id" -o %i 2>/dev/null)" ]] \
    || fail "the experiment's jobs still run after 10 minutes"
[[ -f "$exp_dir/summary.md" && -f "$exp_dir/summary.csv" ]] || fail "the summary job wrote no summary.md / summary.csv"

say "the same trials locally"
"$phalanx_bin" experiment "$exp_spec" --quick --out "$work/run/experiment-local" >&2 \
    || fail "the local run of the spec failed"
"$python_bin" - "$exp_dir" "$work/run/experiment-local" <<'EOF' || fail "the job array's trials differ from the local run's"
import json
import sys
from pathlib import Path

slurm, local = Path(sys.argv[1]), Path(sys.argv[2])
a = sorted(p.relative_to(slurm) for p in (slurm / "trials").glob("*/*.json"))
b = sorted(p.relative_to(local) for p in (local / "trials").glob("*/*.json"))
if a != b or len(a) != 6:
    sys.exit(f"trial files: job array {list(map(str, a))}, local {list(map(str, b))}")
keys = ("seed", "accuracy", "under_threshold", "rms_keypoint", "rms_joint", "frames", "comparisons")
for p in a:
    ra, rb = json.loads((slurm / p).read_text()), json.loads((local / p).read_text())
    diff = [k for k in keys if ra[k] != rb[k]]
    if diff:
        sys.exit(f"{p}: {diff} differ: {[ra[k] for k in diff]} vs {[rb[k] for k in diff]}")
md = (slurm / "summary.md").read_text()
if "6 of 6 trials finished" not in md or "93.3/92.89 (5)" not in md:
    sys.exit("summary.md lacks the trials or the seed's column:\n" + md)
print(f"ok: {len(a)} trials, the same numbers from the job array and the local run")
EOF
say "passed"
