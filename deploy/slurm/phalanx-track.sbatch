#!/bin/bash
#SBATCH --job-name=phalanx-track
#SBATCH --ntasks=3
#SBATCH --cpus-per-task=1
#SBATCH --output=phalanx-track-%j.out
#
# phalanx-track.sbatch: distributed hand tracking as one Slurm job.
#
# One allocation, one `srun --exact` step for the coordinator and one per
# worker, all started in the background and waited on. (A heterogeneous job
# would express coordinator + workers more directly, but Slurm only starts
# those across two or more nodes; plain steps run on one node or many.)
#
# The coordinator listens on every interface of its node, so the job makes
# CURVE keys of its own (`phalanx keys RUN_DIR/keys`) and every step uses them
# (--auth-dir): only this job's workers can join.
#
# Usage:
#   sbatch [SBATCH OPTIONS] phalanx-track.sbatch SEQ [COORDINATOR OPTIONS...]
#
#   The #SBATCH lines above are defaults (3 tasks: the coordinator and two
#   workers); options on the sbatch command line override them. Add --time
#   where the cluster's default limit is too short or too long.
#
#   SEQ                   sequence directory (or PHALANX_SEQ); relative paths
#                         are taken from the submit directory.
#   COORDINATOR OPTIONS   passed verbatim to `phalanx coordinator`, e.g.
#                         --model constrained --particles 32 --max-frames 20
#
# Parameters (environment variables; sbatch exports the submitting shell's
# environment by default, so `PHALANX_DEVICE=cuda sbatch ...` works):
#   PHALANX_DEVICE        cpu (default) or cuda.
#   PHALANX_WORKERS       number of worker steps. Default: with cuda, the GPUs
#                         of the allocation (SLURM_GPUS_ON_NODE x nodes) when
#                         Slurm reports them; otherwise SLURM_NTASKS - 1 (one
#                         task is the coordinator's).
#   PHALANX_GPU_BIND      gres (default): each cuda worker step asks Slurm for
#                         one GPU (--gres=gpu:1), Slurm sets
#                         CUDA_VISIBLE_DEVICES and the worker uses cuda:0.
#                         index: for nodes whose GPUs are not Slurm GRES;
#                         worker i uses cuda:(i mod PHALANX_GPUS_PER_NODE);
#                         one node only.
#   PHALANX_GPUS_PER_NODE GPUs per node for PHALANX_GPU_BIND=index (default:
#                         SLURM_GPUS_ON_NODE, else nvidia-smi's count).
#   PHALANX_CAMERAS       comma-separated camera subset (--cameras); default:
#                         every camera of the sequence. The coordinator spreads
#                         cameras over workers (several per worker when fewer
#                         workers, particle slices when more).
#   PHALANX_PORT          coordinator TCP port (default 0: a free port chosen
#                         when it binds, so jobs sharing a node never clash;
#                         set one where a firewall allows only known ports).
#   PHALANX_RUN_DIR       where the address file, the job's keys and the step
#                         logs go (default
#                         $SLURM_SUBMIT_DIR/phalanx-$SLURM_JOB_ID). Must be on
#                         a filesystem every node of the job sees.
#   PHALANX_OUT           tracks file (default $PHALANX_RUN_DIR/tracks.npz).
#   PHALANX_BIN           the phalanx executable (default: `phalanx` on PATH,
#                         resolved to an absolute path; it must exist at that
#                         path on every node).
#   PHALANX_WORKER_ARGS   extra words for every `phalanx worker`.
#   PHALANX_ADDRESS_TIMEOUT  seconds to wait for the coordinator to listen
#                         (default 600).
#   PHALANX_WORKER_GRACE  seconds the coordinator may run on after every
#                         worker step has ended, and the workers after the
#                         coordinator has ended, before the rest is stopped
#                         (default 60).
#   PHALANX_STEP_MEM      --mem of every step (default 0: each step may use
#                         the job's memory without reserving it, so parallel
#                         steps never block each other on memory).
#   PHALANX_DRY_RUN=1     print the srun commands instead of running them;
#                         works outside Slurm. PHALANX_DRY_RUN_ADDRESS stands
#                         in for the address the coordinator would write.
#
# Exit status: the coordinator step's. Worker steps are stopped when the
# coordinator fails, and the coordinator is stopped (exit 1) when every worker
# step has ended while it still runs, rather than waiting out the time limit.

set -u -o pipefail

die() { printf 'phalanx-track: error: %s\n' "$*" >&2; exit 2; }
log() { printf 'phalanx-track: %s\n' "$*" >&2; }
is_uint() { [[ "$1" =~ ^[0-9]+$ ]]; }

dry_run=0
case "${PHALANX_DRY_RUN:-0}" in
    0 | "") ;;
    1) dry_run=1 ;;
    *) die "PHALANX_DRY_RUN must be 0 or 1, got '${PHALANX_DRY_RUN}'" ;;
esac

if [[ -z "${SLURM_JOB_ID:-}" && $dry_run -eq 0 ]]; then
    die "not inside a Slurm job (SLURM_JOB_ID is unset): submit with sbatch, or set PHALANX_DRY_RUN=1 to print the commands"
fi
job_id="${SLURM_JOB_ID:-dryrun}"
submit_dir="${SLURM_SUBMIT_DIR:-$PWD}"
ntasks="${SLURM_NTASKS:-}"
nnodes="${SLURM_JOB_NUM_NODES:-1}"
cpus_per_task="${SLURM_CPUS_PER_TASK:-1}"

# --- sequence and coordinator options ------------------------------------------

seq="${PHALANX_SEQ:-}"
if [[ -z "$seq" ]]; then
    [[ $# -ge 1 ]] || die "no sequence: pass SEQ as the first argument or set PHALANX_SEQ"
    seq="$1"
    shift
fi
[[ "$seq" == /* ]] || seq="$submit_dir/$seq"
[[ -d "$seq" ]] || die "sequence directory '$seq' does not exist"
coordinator_opts=("$@")

# --- device and worker count ---------------------------------------------------

device="${PHALANX_DEVICE:-cpu}"
gpu_bind="${PHALANX_GPU_BIND:-gres}"
case "$device" in
    cpu | cuda) ;;
    *) die "PHALANX_DEVICE must be cpu or cuda, got '$device' (per-worker GPU numbers come from PHALANX_GPU_BIND)" ;;
esac
case "$gpu_bind" in
    gres | index) ;;
    *) die "PHALANX_GPU_BIND must be gres or index, got '$gpu_bind'" ;;
esac

workers="${PHALANX_WORKERS:-}"
if [[ -z "$workers" ]]; then
    if [[ "$device" == cuda ]] && is_uint "${SLURM_GPUS_ON_NODE:-}" && [[ "${SLURM_GPUS_ON_NODE}" -gt 0 ]]; then
        workers=$((SLURM_GPUS_ON_NODE * nnodes))
    elif is_uint "$ntasks"; then
        workers=$((ntasks - 1))
    else
        die "cannot tell how many workers to start: set PHALANX_WORKERS (or submit with --ntasks=WORKERS+1)"
    fi
fi
is_uint "$workers" && [[ "$workers" -ge 1 ]] \
    || die "need at least one worker, got PHALANX_WORKERS='$workers' (with --ntasks=N, N-1 workers start; N >= 2)"
if is_uint "$ntasks" && [[ $((workers + 1)) -gt "$ntasks" ]]; then
    # --exact steps beyond the allocation's tasks would queue forever inside the job
    die "$workers workers + 1 coordinator need $((workers + 1)) tasks but the allocation has $ntasks: submit with --ntasks=$((workers + 1))"
fi

gpus_per_node=""
if [[ "$device" == cuda && "$gpu_bind" == index ]]; then
    [[ "$nnodes" -eq 1 ]] || die "PHALANX_GPU_BIND=index numbers GPUs on one node, but the job has $nnodes nodes: use PHALANX_GPU_BIND=gres"
    gpus_per_node="${PHALANX_GPUS_PER_NODE:-${SLURM_GPUS_ON_NODE:-}}"
    if [[ -z "$gpus_per_node" ]] && command -v nvidia-smi >/dev/null 2>&1; then
        gpus_per_node="$(nvidia-smi -L 2>/dev/null | grep -c '^GPU ')"
    fi
    is_uint "$gpus_per_node" && [[ "$gpus_per_node" -ge 1 ]] \
        || die "PHALANX_GPU_BIND=index needs the GPU count: set PHALANX_GPUS_PER_NODE"
fi

# --- paths, port, executable ---------------------------------------------------

run_dir="${PHALANX_RUN_DIR:-$submit_dir/phalanx-$job_id}"
[[ "$run_dir" == /* ]] || run_dir="$submit_dir/$run_dir"
out="${PHALANX_OUT:-$run_dir/tracks.npz}"
[[ "$out" == /* ]] || out="$submit_dir/$out"
address_file="$run_dir/coordinator.address"
key_dir="$run_dir/keys"

port="${PHALANX_PORT:-0}"
is_uint "$port" && [[ "$port" -le 65535 ]] || die "PHALANX_PORT must be a TCP port (0: any free one), got '$port'"

bin="${PHALANX_BIN:-phalanx}"
if [[ "$bin" != /* ]]; then
    resolved="$(command -v "$bin" 2>/dev/null || true)"
    if [[ -n "$resolved" ]]; then
        bin="$resolved"
    elif [[ $dry_run -eq 0 ]]; then
        die "'$bin' is not on PATH: activate the phalanx environment before sbatch, or set PHALANX_BIN to its absolute path"
    fi
fi
[[ $dry_run -eq 1 || -x "$bin" ]] || die "PHALANX_BIN '$bin' is not an executable file"

address_timeout="${PHALANX_ADDRESS_TIMEOUT:-600}"
grace="${PHALANX_WORKER_GRACE:-60}"
step_mem="${PHALANX_STEP_MEM:-0}"
is_uint "$address_timeout" || die "PHALANX_ADDRESS_TIMEOUT must be whole seconds, got '$address_timeout'"
is_uint "$grace" || die "PHALANX_WORKER_GRACE must be whole seconds, got '$grace'"

# shellcheck disable=SC2206  # word splitting is the point: a string of extra options
worker_extra=(${PHALANX_WORKER_ARGS:-})
cameras_opt=()
[[ -n "${PHALANX_CAMERAS:-}" ]] && cameras_opt=(--cameras "$PHALANX_CAMERAS")

# --- steps ---------------------------------------------------------------------

# Every step: one task on one node with exactly its own CPUs (--exact), so the
# steps run side by side instead of each claiming the whole allocation.
step_common=(--exact --nodes=1 --ntasks=1 --cpus-per-task="$cpus_per_task" --mem="$step_mem")

coordinator_cmd=(srun "${step_common[@]}" --gres=none --job-name=phalanx-coordinator
    --output="$run_dir/coordinator.log"
    "$bin" coordinator "$seq" --listen "tcp://*:$port" --expect-workers "$workers"
    --out "$out" --address-file "$address_file" --auth-dir "$key_dir" "${cameras_opt[@]}"
    "${coordinator_opts[@]}")

worker_cmd() {  # worker_cmd INDEX ADDRESS -> fills the array `cmd`
    local i=$1 addr=$2 binding dev
    if [[ "$device" == cpu ]]; then
        binding=(--gres=none); dev=cpu
    elif [[ "$gpu_bind" == gres ]]; then
        # Slurm narrows CUDA_VISIBLE_DEVICES to the step's one GPU, which is cuda:0 inside it
        binding=(--gres=gpu:1); dev=cuda:0
    else
        binding=(--gres=none); dev="cuda:$((i % gpus_per_node))"
    fi
    cmd=(srun "${step_common[@]}" "${binding[@]}" --job-name="phalanx-worker-$i"
        --output="$(printf '%s/worker-%02d.log' "$run_dir" "$i")"
        "$bin" worker --connect "$addr" --device "$dev" --auth-dir "$key_dir" "${worker_extra[@]}")
}

print_cmd() { printf '%q ' "$@" | sed 's/ $//'; printf '\n'; }

if [[ $dry_run -eq 1 ]]; then
    printf '# make the CURVE keys of this job: %s\n' "$(print_cmd "$bin" keys "$key_dir")"
    print_cmd "${coordinator_cmd[@]}"
    shown_port=$port
    [[ $port -eq 0 ]] && shown_port=PORT
    addr="${PHALANX_DRY_RUN_ADDRESS:-tcp://$(hostname):$shown_port}"
    printf '# wait for %s, then start the workers with the address it holds (dry run: %s)\n' "$address_file" "$addr"
    for ((i = 0; i < workers; i++)); do
        worker_cmd "$i" "$addr"
        print_cmd "${cmd[@]}"
    done
    exit 0
fi

mkdir -p "$run_dir" "$(dirname "$out")" || die "cannot create '$run_dir'"
# A stale address from an earlier job with the same run dir would send the
# workers to a dead coordinator.
rm -f "$address_file"
# Fresh keys for every job (a run dir reused from an earlier job keeps none):
# the coordinator admits only workers holding this job's client key.
rm -rf "$key_dir"
(umask 077 && "$bin" keys "$key_dir" >/dev/null) || die "cannot make CURVE keys in '$key_dir' ('$bin keys' failed)"

coordinator_pid=""
worker_pids=()

alive() { kill -0 "$1" 2>/dev/null; }

# srun forwards SIGTERM to its step; whatever still runs when this script
# exits is killed by Slurm with the job, so a bounded wait is enough here.
stop_steps() {
    local pid deadline=$((SECONDS + 15))
    for pid in "$@"; do alive "$pid" && kill -TERM "$pid" 2>/dev/null; done
    for pid in "$@"; do
        while alive "$pid" && [[ $SECONDS -lt $deadline ]]; do sleep 0.5; done
        alive "$pid" && kill -KILL "$pid" 2>/dev/null
    done
    return 0
}
on_exit() { stop_steps ${coordinator_pid:+"$coordinator_pid"} "${worker_pids[@]}"; }
trap on_exit EXIT
trap 'log "signalled, stopping the steps"; exit 143' TERM INT

show_log() {  # show_log FILE: the tail of a step log, for the job's output
    [[ -f "$1" ]] || { log "(no log at $1)"; return; }
    log "--- last lines of $1 ---"
    tail -n 40 "$1" >&2
    log "--- end of $1 ---"
}

log "job $job_id: coordinator + $workers $device worker(s) on $nnodes node(s); sequence $seq; run dir $run_dir"
print_cmd "${coordinator_cmd[@]}" >&2
"${coordinator_cmd[@]}" </dev/null &
coordinator_pid=$!

# The address comes from the coordinator itself once it listens, so it names a
# host the workers can reach and a port that is really bound.
deadline=$((SECONDS + address_timeout))
until [[ -s "$address_file" ]]; do
    if ! alive "$coordinator_pid"; then
        wait "$coordinator_pid"; rc=$?
        log "the coordinator exited (status $rc) before it wrote $address_file"
        show_log "$run_dir/coordinator.log"
        exit $((rc == 0 ? 1 : rc))
    fi
    if [[ $SECONDS -ge $deadline ]]; then
        log "no address in $address_file after ${address_timeout}s (PHALANX_ADDRESS_TIMEOUT)"
        show_log "$run_dir/coordinator.log"
        exit 1
    fi
    sleep 1
done
address="$(head -n 1 "$address_file")"
[[ "$address" =~ ^tcp://[^[:space:]]+:[0-9]+$ ]] \
    || { log "$address_file holds '$address', not a tcp://HOST:PORT address"; exit 1; }
log "coordinator listening at $address"

for ((i = 0; i < workers; i++)); do
    worker_cmd "$i" "$address"
    print_cmd "${cmd[@]}" >&2
    "${cmd[@]}" </dev/null &
    worker_pids+=($!)
done

worker_rc=()
reap_workers() {  # record and report each worker step's status once it ends
    local i
    for ((i = 0; i < workers; i++)); do
        [[ -z "${worker_rc[i]:-}" ]] || continue
        alive "${worker_pids[i]}" && continue
        wait "${worker_pids[i]}"; worker_rc[i]=$?
        [[ ${worker_rc[i]} -eq 0 ]] || log "worker step $i exited with status ${worker_rc[i]}"
    done
}

# Polling rather than `wait -n -p`, which needs bash 5.1.
workers_gone_at=""
while alive "$coordinator_pid"; do
    reap_workers
    if [[ ${#worker_rc[@]} -eq $workers ]]; then
        : "${workers_gone_at:=$SECONDS}"
        if [[ $((SECONDS - workers_gone_at)) -ge $grace ]]; then
            log "every worker step ended ${grace}s ago but the coordinator still runs; stopping it"
            for ((i = 0; i < workers; i++)); do show_log "$(printf '%s/worker-%02d.log' "$run_dir" "$i")"; done
            stop_steps "$coordinator_pid"
            wait "$coordinator_pid" 2>/dev/null
            show_log "$run_dir/coordinator.log"
            exit 1
        fi
    fi
    sleep 1
done
wait "$coordinator_pid"; coordinator_rc=$?

if [[ $coordinator_rc -ne 0 ]]; then
    log "the coordinator failed (status $coordinator_rc); stopping the worker steps"
    stop_steps "${worker_pids[@]}"
    show_log "$run_dir/coordinator.log"
    exit "$coordinator_rc"
fi

# After BYE the workers leave by themselves; only stragglers are stopped.
deadline=$((SECONDS + grace))
for pid in "${worker_pids[@]}"; do
    while alive "$pid" && [[ $SECONDS -lt $deadline ]]; do sleep 0.5; done
done
stragglers=0
for pid in "${worker_pids[@]}"; do alive "$pid" && stragglers=$((stragglers + 1)); done
if [[ $stragglers -gt 0 ]]; then
    log "$stragglers worker step(s) still running ${grace}s after the coordinator finished; stopping them"
    stop_steps "${worker_pids[@]}"
fi
reap_workers

if [[ ! -s "$out" ]]; then
    log "the coordinator exited 0 but wrote no tracks file at $out"
    show_log "$run_dir/coordinator.log"
    exit 1
fi
log "done: tracks in $out, logs in $run_dir"
exit 0
