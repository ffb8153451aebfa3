#!/usr/bin/env bash
# Profile of the chamfer kernels on the GPU machine (after ../shared/gpu/README.md's
# install): compiler resource usage, per-launch timings by variant, and one ncu
# pass over each kernel kind.  Results go to $OUT (or ./gpu-out).
#   SIZES=128,384  CONFIGS=default,LAYOUT[+NAME=VALUE...],...  NCU_CONFIGS=...  NCU=1
set -u
OUT=${OUT:-gpu-out}; mkdir -p "$OUT"
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1
log() { echo "### $*"; }
log "device"; nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.max.sm --format=csv,noheader; date -u
log "timings"
python3 deploy/gpu/profile_kernels.py --sizes "${SIZES:-128,384}" ${CONFIGS:+--configs "$CONFIGS"} \
  --json "$OUT/prof.json" 2>&1 | grep -vE "^Module|^Warp|^ +(CUDA|Devices|\"|Kernel cache|/)" | tee "$OUT/prof.txt"
log "resource usage (registers, stack, spills) of the compiled modules"
cache=$(python3 -c "import warp as wp; wp.config.quiet=True; wp.init(); print(wp.config.kernel_cache_dir)")
for f in $(find "$cache" -name "*.cubin" 2>/dev/null); do
  cuobjdump -res-usage "$f" 2>&1 | grep -A1 "Function" | grep -v -- "--" | paste - - | grep -v serial | sed 's/  */ /g'
done > "$OUT/resources.txt"
cut -c1-160 "$OUT/resources.txt" | head -20
if [ "${NCU:-1}" = 1 ]; then
  log "ncu"
  ncu --clock-control none -k regex:"chamfer_sweep|records_kernel" \
    --section LaunchStats --section Occupancy --section SpeedOfLight --section WarpStateStats \
    --section ComputeWorkloadAnalysis --section InstructionStats \
    python3 deploy/gpu/profile_kernels.py --ncu --configs "${NCU_CONFIGS:-default}" > "$OUT/ncu.txt" 2>&1
  grep -E "^  [a-z_]+.*\(|Registers Per|Achieved Occupancy|Theoretical Occupancy|Duration|Compute \(SM\) Throughput|Memory Throughput|Block Limit|Local|Issued Ipc|Warp Cycles Per Issued|Stall|Executed Ipc" "$OUT/ncu.txt" | head -90
fi
