#!/usr/bin/env bash
# The GPU measurements of docs/benchmarks.md, in one command on the GPU machine
# (after ../shared/gpu/README.md's install). Results go to $OUT (or ./gpu-out).
# The packed Warp has no CPU compiler, so the Warp CPU backend is timed on the
# development machine; numpy and OpenCV run here beside CUDA for the ratios.
#   SWEEP="tiles:1:1:64 pixels:0:4:32"  LAYOUT:FUSED:COARSE:BLOCK_DIM configurations to sweep
#                             (PHALANX_LAYOUT, PHALANX_FUSED, PHALANX_COARSE, PHALANX_BLOCK_DIM)
#   BEST="pixels:0:4:32"      the configuration for the full table and the end-to-end runs
#   WORKERS="1 2 5"           local worker counts for the end-to-end scaling
#   FULL=0                    skip the batch-size table and the second correctness run
set -u
OUT=${OUT:-gpu-out}; mkdir -p "$OUT"
export PYTHONPATH=$HOME/site:$PWD
log() { echo "### $*"; }
cfg() { IFS=: read -r PHALANX_LAYOUT PHALANX_FUSED PHALANX_COARSE PHALANX_BLOCK_DIM <<<"$1"
        export PHALANX_LAYOUT PHALANX_FUSED PHALANX_COARSE PHALANX_BLOCK_DIM; }
tag() { echo "${PHALANX_LAYOUT}_f${PHALANX_FUSED}_c${PHALANX_COARSE}_bd${PHALANX_BLOCK_DIM}"; }
log "device"; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; date -u
for config in ${SWEEP:-"tiles:1:1:64 compact:0:4:32 compact:0:8:32"}; do
  cfg "$config"
  log "sweep $config"
  python3 -m coordinator.bench --sizes 128,384 --batches 4096 --devices cuda --repeats 5 \
    --json "$OUT/sweep_$(tag).json" 2>&1 | grep -E "^ *(128|384) " | tail -2
done
# the fastest swept pair at 128 px, unless BEST names one
best=$(python3 - "$OUT" <<'PY'
import glob, json, sys
rates = {}
for f in glob.glob(sys.argv[1] + "/sweep_*.json"):
    ms = [m for m in json.load(open(f))["measurements"] if m["backend"] == "warp-cuda" and m["size"] == 128]
    if ms:
        d = ms[0]["details"]
        tag = f"{d['layout']}:{int(d['fused'])}:{d['coarse']}:{d['block_dim']}"
        rates[tag] = ms[0]["comparisons_per_second"]
print(max(rates, key=rates.get) if rates else "pixels:0:4:32")
PY
)
cfg "${BEST:-$best}"
log "correctness on CUDA ($(tag); and the tiles layout fused)"
python3 -m pytest -q -p no:cacheprovider -k cuda tests/test_pose_chamfer.py tests/test_render.py 2>&1 | tail -2
[ "${FULL:-1}" = 1 ] && PHALANX_LAYOUT=tiles PHALANX_COARSE=1 PHALANX_FUSED=1 python3 -m pytest -q -p no:cacheprovider -k cuda tests/test_pose_chamfer.py 2>&1 | tail -1
if [ "${FULL:-1}" = 1 ]; then
  log "kernel bench, numpy + OpenCV + CUDA in one run"
  python3 -m coordinator.bench --sizes 128,384 --batches 256,1024,4096 --devices cuda --repeats 3 \
    --json "$OUT/bench.json" 2>&1 | grep -E "^ *(size|128|384) "
fi
for s in 128 384; do
  log "end to end, in process, 5 x 1024 x 10, ${s}px"
  python3 -m coordinator.bench --end-to-end --cameras 5 --particles 1024 --repeat 10 --size $s --frames 30 \
    --device cuda --json "$OUT/e2e_inproc_$s.json" 2>&1 | grep -vE "^Module|^\[worker" | tail -11
done
for w in ${WORKERS:-"1 2 5"}; do
  log "end to end, $w local workers on one GPU, 5 x 1024 x 10, 128px"
  python3 -m coordinator.bench --end-to-end --cameras 5 --particles 1024 --repeat 10 --size 128 --frames 30 \
    --device cuda --workers $w --json "$OUT/e2e_workers$w.json" 2>&1 | grep -vE "^Module|^\[worker" | tail -9
done
