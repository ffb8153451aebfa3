#!/bin/bash
#SBATCH --job-name=phalanx-experiment
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=1
#
# experiment.sbatch: `phalanx experiment` as Slurm jobs: one job prepares the
# data, a job array runs the trials (a chunk of them an array task, every
# task writing its trials' JSON files into the shared DIR), and a job that
# depends on the array writes the summary.
#
# Usage (on a login node, with bash, not sbatch: it submits its own jobs):
#   bash deploy/slurm/experiment.sbatch SPEC DIR [EXPERIMENT OPTIONS...]
#
#   SPEC      an experiment spec (experiments/*.toml)
#   DIR       the experiment's folder, on a filesystem every node sees;
#             relative paths are taken from the current directory
#   EXPERIMENT OPTIONS  passed to every `phalanx experiment run`, e.g.
#             --quick, --device cuda, --jobs 4 (trials at once in one task)
#
#   Trial i of the spec's list runs in array task i mod TASKS; a task skips
#   the trials whose files exist, so resubmitting after a failure or a time
#   limit runs only what is missing. A DIR that holds the run of another
#   spec, --quick setting or takes is refused before anything is submitted.
#   The summary job runs after the array whatever its tasks' states
#   (afterany), and counts the trials that are in.
#
# Parameters (environment variables of the submitting shell):
#   PHALANX_TRIALS_PER_TASK  trials an array task runs (default 31: about one
#                         cell's worth; the array has ceil(trials / this) tasks).
#   PHALANX_MAX_TASKS     at most this many array tasks (default 1000).
#   PHALANX_ARRAY_LIMIT   at most this many tasks at once (--array=...%N).
#   PHALANX_SBATCH_ARGS   extra sbatch options of every job, e.g.
#                         "--time=04:00:00 --partition=gpu --gres=gpu:1".
#   PHALANX_BIN           the phalanx executable (default: `phalanx` on PATH,
#                         resolved to an absolute path every node must have).
#   PHALANX_DRY_RUN=1     print the commands instead of submitting or running
#                         them; PHALANX_DRY_RUN_TRIALS stands in for the
#                         spec's trial count (else `phalanx ... --count`).
#
# Inside the jobs the script runs as `experiment.sbatch prepare|trials|summarize
# SPEC DIR [TASKS] [OPTIONS...]`.

set -u -o pipefail

die() { printf 'phalanx-experiment: error: %s\n' "$*" >&2; exit 2; }
log() { printf 'phalanx-experiment: %s\n' "$*" >&2; }
is_uint() { [[ "$1" =~ ^[0-9]+$ ]]; }

dry_run=0
case "${PHALANX_DRY_RUN:-0}" in
    0 | "") ;;
    1) dry_run=1 ;;
    *) die "PHALANX_DRY_RUN must be 0 or 1, got '${PHALANX_DRY_RUN}'" ;;
esac

script="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/$(basename "${BASH_SOURCE[0]}")"
# inside a job, Slurm runs a copy of the script: the jobs get this path as an argument
[[ -n "${PHALANX_EXPERIMENT_SCRIPT:-}" ]] && script="$PHALANX_EXPERIMENT_SCRIPT"

role=submit
case "${1:-}" in
    prepare | trials | summarize) role="$1"; shift ;;
esac
if [[ "$role" == submit && -n "${SLURM_JOB_ID:-}" && $dry_run -eq 0 ]]; then
    die "run this script with bash on a login node, not with sbatch: it submits its own jobs"
fi

[[ $# -ge 2 ]] || die "usage: experiment.sbatch SPEC DIR [EXPERIMENT OPTIONS...]"
spec="$1"
dir="$2"
shift 2
[[ "$spec" == /* ]] || spec="$PWD/$spec"
[[ "$dir" == /* ]] || dir="$PWD/$dir"
[[ -f "$spec" ]] || die "spec '$spec' does not exist"

bin="${PHALANX_BIN:-phalanx}"
if [[ "$bin" != /* ]]; then
    resolved="$(command -v "$bin" 2>/dev/null || true)"
    if [[ -n "$resolved" ]]; then
        bin="$resolved"
    elif [[ $dry_run -eq 0 ]]; then
        die "'$bin' is not on PATH: activate phalanx's environment or set PHALANX_BIN"
    fi
fi

run() {
    if [[ $dry_run -eq 1 ]]; then
        printf '%q ' "$@"
        printf '\n'
    else
        log "$(printf '%q ' "$@")"
        "$@"
    fi
}

case "$role" in
    prepare)
        run "$bin" experiment run "$spec" --out "$dir" --prepare-only "$@"
        exit $?
        ;;
    trials)
        [[ $# -ge 1 ]] && is_uint "$1" || die "trials: expected the number of array tasks after DIR"
        tasks="$1"
        shift
        task="${SLURM_ARRAY_TASK_ID:-}"
        is_uint "$task" || die "trials: not an array task (SLURM_ARRAY_TASK_ID is '${task}')"
        run "$bin" experiment run "$spec" --out "$dir" --chunk "$task/$tasks" "$@"
        exit $?
        ;;
    summarize)
        run "$bin" experiment summarize "$dir"
        exit $?
        ;;
esac

# --- submit ------------------------------------------------------------------------

per_task="${PHALANX_TRIALS_PER_TASK:-31}"
max_tasks="${PHALANX_MAX_TASKS:-1000}"
is_uint "$per_task" && [[ "$per_task" -ge 1 ]] || die "PHALANX_TRIALS_PER_TASK must be a positive integer, got '$per_task'"
is_uint "$max_tasks" && [[ "$max_tasks" -ge 1 ]] || die "PHALANX_MAX_TASKS must be a positive integer, got '$max_tasks'"
limit=""
if [[ -n "${PHALANX_ARRAY_LIMIT:-}" ]]; then
    is_uint "$PHALANX_ARRAY_LIMIT" && [[ "$PHALANX_ARRAY_LIMIT" -ge 1 ]] \
        || die "PHALANX_ARRAY_LIMIT must be a positive integer, got '$PHALANX_ARRAY_LIMIT'"
    limit="%$PHALANX_ARRAY_LIMIT"
fi

if [[ $dry_run -eq 1 && -n "${PHALANX_DRY_RUN_TRIALS:-}" ]]; then
    trials="$PHALANX_DRY_RUN_TRIALS"
else
    # a bad spec, or a DIR that holds another run (another spec, --quick setting or takes), fails
    # here, before anything is submitted, with phalanx's own message
    trials="$("$bin" experiment run "$spec" --out "$dir" --count "$@")" \
        || die "phalanx refused the spec or DIR (above)"
fi
is_uint "$trials" && [[ "$trials" -ge 1 ]] || die "the spec has no trials (got '$trials')"
tasks=$(((trials + per_task - 1) / per_task))
[[ "$tasks" -gt "$max_tasks" ]] && tasks="$max_tasks"

read -r -a extra <<<"${PHALANX_SBATCH_ARGS:-}"
[[ $dry_run -eq 1 ]] || mkdir -p "$dir/slurm"
common=(--parsable --chdir="$PWD" --export=ALL,PHALANX_BIN="$bin",PHALANX_EXPERIMENT_SCRIPT="$script" "${extra[@]}")

submit() {
    # the job id sbatch prints (--parsable: "ID" or "ID;CLUSTER")
    if [[ $dry_run -eq 1 ]]; then
        printf '%q ' sbatch "$@" >&2
        printf '\n' >&2
        printf '%s\n' "$((1000 + ${#submitted[@]}))"
    else
        sbatch "$@" | cut -d';' -f1
    fi
}
submitted=()

prep="$(submit "${common[@]}" --job-name=phalanx-exp-prepare --output="$dir/slurm/prepare-%j.out" \
    "$script" prepare "$spec" "$dir" "$@")" || die "sbatch (prepare) failed"
submitted+=("$prep")
array="$(submit "${common[@]}" --job-name=phalanx-exp-trials --dependency=afterok:"$prep" \
    --array=0-$((tasks - 1))"$limit" --output="$dir/slurm/trials-%A_%a.out" \
    "$script" trials "$spec" "$dir" "$tasks" "$@")" || die "sbatch (trials) failed"
submitted+=("$array")
summary="$(submit "${common[@]}" --job-name=phalanx-exp-summary --dependency=afterany:"$array" \
    --output="$dir/slurm/summary-%j.out" "$script" summarize "$spec" "$dir")" || die "sbatch (summary) failed"
submitted+=("$summary")
log "$trials trials in $tasks array tasks: prepare $prep, trials $array, summary $summary -> $dir/summary.md"
printf '%s %s %s\n' "$prep" "$array" "$summary"
