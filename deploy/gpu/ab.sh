#!/usr/bin/env bash
# A/B of worker variants on one machine, kernel profile and end to end in process.
#   VARIANTS="ab/old ab/new ab/old+PHALANX_FAST_MATH=1": directories that hold a
#   worker/ package (put first on PYTHONPATH), each optionally with environment
#   settings after a "+";  ROUNDS=2 (profile rounds, variants interleaved);  E2E=1;
#   SIZES=128,384;  CONFIGS=sweep:0:2:32,sweep:0:4:32
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
R=$PWD
variant() {  # variant command...: run with the variant's package and environment
  local dir=${1%%+*} env=""; [[ "$1" == *+* ]] && env=${1#*+}; shift
  env PYTHONPATH=$HOME/site:$R/$dir:$R $env "$@"
}
name() { echo "$1" | tr -c 'A-Za-z0-9\n' _; }
for round in $(seq ${ROUNDS:-2}); do for v in ${VARIANTS:-ab/old .}; do
  variant $v timeout 120 python3 deploy/gpu/profile_kernels.py --sizes ${SIZES:-128,384} \
    --configs ${CONFIGS:-sweep:0:2:32,sweep:0:4:32} --metrics chamfer --repeats 5 \
    --json $OUT/prof_$(name $v)_$round.json 2>&1 | grep -E "^ *[0-9]+ sweep" | sed "s|^|$v r$round |"
done; done
if [ "${E2E:-1}" = 1 ]; then for v in ${VARIANTS:-ab/old .}; do
  # from another directory: python -m puts the working directory first on sys.path
  (cd /tmp && variant $v timeout 90 python3 -m coordinator.bench --end-to-end --cameras 5 --particles 1024 \
    --repeat 10 --size 128 --frames 40 --device cuda --workers 0 --json $OUT/e2e_$(name $v).json 2>&1 \
    | grep -E "frames/s" | sed "s|^|$v |")
done; fi
