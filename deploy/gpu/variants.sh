#!/usr/bin/env bash
# Compiler-option variants of one kernel configuration, one process each (the
# options are read when the module is imported), results in $OUT/variant_*.json.
#   CONFIG=sweep:0:2:32 SIZES=128 VARIANTS="- PHALANX_MAX_REGISTERS=128 PHALANX_FAST_MATH=1"
# "-" is the default options; a variant may join several NAME=VALUE with "+".
set -u
OUT=${OUT:-gpu-out}; mkdir -p "$OUT"
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1
i=0
for v in ${VARIANTS:--}; do
  i=$((i + 1))
  env_args=()
  [ "$v" = - ] || IFS=+ read -r -a env_args <<<"$v"
  echo "### variant $i: $v"
  env "${env_args[@]}" timeout "${LIMIT:-120}" python3 deploy/gpu/profile_kernels.py --sizes "${SIZES:-128}" \
    --metrics "${METRICS:-chamfer}" --repeats 5 --configs "${CONFIG:-sweep:0:2:32}" --json "$OUT/variant_$i.json" 2>&1 \
    | grep -E "^ *[0-9]+ " | grep -v pose_prims
done
