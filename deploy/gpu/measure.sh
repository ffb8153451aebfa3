#!/usr/bin/env bash
# The GPU measurements of docs/benchmarks.md, in one command on the GPU machine
# (after ../shared/gpu/README.md's install). Results go to $OUT (or ./gpu-out).
set -u
OUT=${OUT:-gpu-out}; mkdir -p "$OUT"
export PYTHONPATH=$HOME/site:$PWD
log() { echo "### $*"; }
log "device"; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
date -u
log "correctness on CUDA"
python3 -m pytest -q -p no:cacheprovider tests/test_pose_chamfer.py tests/test_render.py 2>&1 | tail -4
if [ "${SWEEP:-1}" = 1 ]; then
  for bd in 32 64 128 256; do
    log "sweep block_dim=$bd"
    PHALANX_BLOCK_DIM=$bd python3 -m coordinator.bench --sizes 128,384 --batches 4096 --devices cuda \
      --repeats 5 --json "$OUT/sweep_bd$bd.json" 2>&1 | grep -E "warp-cuda|^ *(128|384)" | tail -4
  done
fi
log "kernel bench, all backends in one run"
python3 -m coordinator.bench --sizes 128,384 --batches 256,1024,4096 --devices cpu,cuda --repeats 3 \
  --json "$OUT/bench.json" 2>&1 | tail -20
for s in 128 384; do
  log "end to end, in process, 5 x 1024 x 10, ${s}px"
  python3 -m coordinator.bench --end-to-end --cameras 5 --particles 1024 --repeat 10 --size $s --frames 20 \
    --device cuda --json "$OUT/e2e_inproc_$s.json" 2>&1 | tail -12
done
for w in 1 2 3 5; do
  log "end to end, $w local workers on one GPU, 5 x 1024 x 10, 128px"
  python3 -m coordinator.bench --end-to-end --cameras 5 --particles 1024 --repeat 10 --size 128 --frames 20 \
    --device cuda --workers $w --json "$OUT/e2e_workers$w.json" 2>&1 | tail -12
done
