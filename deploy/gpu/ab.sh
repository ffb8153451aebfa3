#!/usr/bin/env bash
# A/B of worker variants on one machine, kernel profile and end to end in process.
#   VARIANTS="ab/old ab/new ab/old+PHALANX_FAST_MATH=0+PHALANX_MAX_REGISTERS=80": directories
#   that hold a worker/ package (put first on PYTHONPATH), each optionally followed by
#   environment settings, each after a "+" (a setting CONFIGS=... takes the place of
#   CONFIGS for that variant, e.g. for an older tree without a newer layout);  ROUNDS=2
#   (profile rounds, variants interleaved);  E2E=1;  E2E_VARIANTS (default: VARIANTS, e.g.
#   ". .+PHALANX_LAYOUT=sweep-spans" to run one tree end to end with two layouts);
#   SIZES=128,384;  CONFIGS=sweep:0:2:32,sweep:0:4:32
# Results in $OUT: prof_<variant>_<round>.json, e2e_<variant>.json and each run's whole
# output in ab_<variant>_<round>.log / ab_e2e_<variant>.log (the screen shows the rates).
set -u
: "${OUT:?set OUT to the folder for the results}"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
R=$PWD
variant() {  # variant command...: run with the variant's package and environment
  local dir=${1%%+*} settings=()
  [[ "$1" == *+* ]] && IFS=+ read -r -a settings <<< "${1#*+}"
  shift
  env PYTHONPATH="$HOME/site:$R/$dir:$R" "${settings[@]}" "$@"
}
name() { echo "$1" | tr -c 'A-Za-z0-9\n' _; }
for round in $(seq "${ROUNDS:-2}"); do for v in ${VARIANTS:-ab/old .}; do
  log="$OUT/ab_$(name "$v")_$round.log"
  configs=${CONFIGS:-sweep:0:2:32,sweep:0:4:32}
  [[ "$v" =~ \+CONFIGS=([^+]*) ]] && configs=${BASH_REMATCH[1]}
  variant "$v" timeout 120 python3 deploy/gpu/profile_kernels.py --sizes "${SIZES:-128,384}" \
    --configs "$configs" --metrics chamfer --repeats 5 \
    --json "$OUT/prof_$(name "$v")_$round.json" > "$log" 2>&1 || echo "$v r$round: failed, see $log"
  grep -E "^ *[0-9]+ sweep" "$log" | sed "s|^|$v r$round |"
done; done
if [ "${E2E:-1}" = 1 ]; then for v in ${E2E_VARIANTS:-${VARIANTS:-ab/old .}}; do
  log="$OUT/ab_e2e_$(name "$v").log"
  # from another directory: python -m puts the working directory first on sys.path
  (cd /tmp && variant "$v" timeout 90 python3 -m coordinator.bench --end-to-end --cameras 5 --particles 1024 \
    --repeat 10 --size 128 --frames 40 --device cuda --workers 0 --json "$OUT/e2e_$(name "$v").json") > "$log" 2>&1 \
    || echo "$v end to end: failed, see $log"
  grep -E "frames/s" "$log" | sed "s|^|$v |"
done; fi
