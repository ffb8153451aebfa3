#!/usr/bin/env bash
# A/B of worker variants on one machine: VARIANTS="ab/old ab/v1 ." (directories holding a worker/ package)
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader; date -u
for round in $(seq ${ROUNDS:-2}); do for v in ${VARIANTS:-ab/old ab/v1 .}; do
  n=$(echo $v | tr -c 'a-z0-9\n' _)
  PYTHONPATH=$HOME/site:$v:$PWD timeout 120 python3 deploy/gpu/profile_kernels.py --sizes ${SIZES:-128,384} --configs ${CONFIGS:-sweep:0:2:32,sweep:0:4:32} --metrics chamfer --repeats 5 --json $OUT/prof_${n}_$round.json 2>&1 | grep -E "^ *[0-9]+ sweep" | sed "s|^|$v r$round |"
done; done
if [ "${E2E:-1}" = 1 ]; then for v in ${VARIANTS:-ab/old ab/v1 .}; do
  n=$(echo $v | tr -c 'a-z0-9\n' _)
  # from another directory: python -m puts the working directory first on sys.path
  (R=$PWD; cd /tmp && PYTHONPATH=$HOME/site:$R/$v:$R timeout 90 python3 -m coordinator.bench --end-to-end --cameras 5 --particles 1024 --repeat 10 --size 128 --frames 40 --device cuda --workers 0 --json $OUT/e2e_$n.json 2>&1 | grep -E "frames/s" | sed "s|^|$v |")
done; fi
