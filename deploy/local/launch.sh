#!/usr/bin/env bash
# launch.sh: one coordinator and N workers as separate processes on this
# machine, wired the same way as the Slurm job (CURVE keys made for the run,
# address file, then workers). The coordinator binds 127.0.0.1 only.
# For one machine `phalanx track SEQ --workers N` does the same in one
# command; this helper is for watching the two halves separately (each has
# its own log) or for trying the cluster commands before submitting them.
#
# Usage: deploy/local/launch.sh SEQ [COORDINATOR OPTIONS...]
#   PHALANX_WORKERS   workers to start (default 2)
#   PHALANX_DEVICE    cpu (default) or cuda: worker i uses cuda:(i mod GPUs)
#   PHALANX_GPUS      GPU count for cuda (default: nvidia-smi's)
#   PHALANX_PORT      coordinator port (default 0: any free one)
#   PHALANX_RUN_DIR   address file, keys and logs (default ./phalanx-local-PID)
#   PHALANX_OUT       tracks file (default $PHALANX_RUN_DIR/tracks.npz)
#   PHALANX_BIN       phalanx executable (default: phalanx on PATH)
# Exits with the coordinator's status; the workers are stopped on exit,
# Ctrl-C included.
set -u -o pipefail

die() { printf 'launch.sh: error: %s\n' "$*" >&2; exit 2; }
log() { printf 'launch.sh: %s\n' "$*" >&2; }

[[ $# -ge 1 ]] || die "usage: $0 SEQ [COORDINATOR OPTIONS...]"
seq="$1"; shift
[[ -d "$seq" ]] || die "sequence directory '$seq' does not exist"
workers="${PHALANX_WORKERS:-2}"
[[ "$workers" =~ ^[1-9][0-9]*$ ]] || die "PHALANX_WORKERS must be a positive integer, got '$workers'"
device="${PHALANX_DEVICE:-cpu}"
case "$device" in cpu | cuda) ;; *) die "PHALANX_DEVICE must be cpu or cuda, got '$device'" ;; esac
bin="${PHALANX_BIN:-phalanx}"
command -v "$bin" >/dev/null 2>&1 || die "'$bin' not found: activate the phalanx environment or set PHALANX_BIN"

gpus=1
if [[ "$device" == cuda ]]; then
    gpus="${PHALANX_GPUS:-$(nvidia-smi -L 2>/dev/null | grep -c '^GPU ')}"
    [[ "$gpus" =~ ^[1-9][0-9]*$ ]] || die "no GPUs found for PHALANX_DEVICE=cuda (set PHALANX_GPUS)"
fi

# Port 0: the coordinator binds any free port and reports it in the address file.
port="${PHALANX_PORT:-0}"
[[ "$port" =~ ^[0-9]+$ ]] || die "PHALANX_PORT must be a port number, got '$port'"
run_dir="${PHALANX_RUN_DIR:-$PWD/phalanx-local-$$}"
out="${PHALANX_OUT:-$run_dir/tracks.npz}"
address_file="$run_dir/coordinator.address"
key_dir="$run_dir/keys"
mkdir -p "$run_dir" || die "cannot create '$run_dir'"
rm -f "$address_file"
# Keys of this run only: the coordinator admits workers holding them (CURVE).
rm -rf "$key_dir"
(umask 077 && "$bin" keys "$key_dir" >/dev/null) || die "cannot make CURVE keys in '$key_dir' ('$bin keys' failed)"

pids=()
cleanup() {
    local pid
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null; done
    for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null; done
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

"$bin" coordinator "$seq" --listen "tcp://127.0.0.1:$port" --expect-workers "$workers" --out "$out" \
    --address-file "$address_file" --auth-dir "$key_dir" "$@" >"$run_dir/coordinator.log" 2>&1 &
coordinator=$!
pids+=("$coordinator")

for _ in $(seq 600); do
    [[ -s "$address_file" ]] && break
    kill -0 "$coordinator" 2>/dev/null || { wait "$coordinator"; rc=$?; log "coordinator exited ($rc) before listening:"; cat "$run_dir/coordinator.log" >&2; exit $((rc ? rc : 1)); }
    sleep 0.2
done
[[ -s "$address_file" ]] || die "coordinator did not write $address_file within 120 s"
address="$(head -n 1 "$address_file")"
log "coordinator at $address; starting $workers $device worker(s); logs in $run_dir"

for ((i = 0; i < workers; i++)); do
    dev=cpu
    [[ "$device" == cuda ]] && dev="cuda:$((i % gpus))"
    "$bin" worker --connect "$address" --device "$dev" --auth-dir "$key_dir" >"$(printf '%s/worker-%02d.log' "$run_dir" "$i")" 2>&1 &
    pids+=($!)
done

wait "$coordinator"; rc=$?
if [[ $rc -ne 0 ]]; then
    log "coordinator failed ($rc):"
    tail -n 40 "$run_dir/coordinator.log" >&2
else
    log "done: $out"
fi
exit $rc
