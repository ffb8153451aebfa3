#!/usr/bin/env bash
# One lean GPU session (after ../shared/gpu/README.md's install), most wanted
# first, each step under its own time limit, results in $OUT: the kernel
# profile by layout, end to end in process at 128 and 384 px with the device
# defaults, the CUDA correctness tests, end to end through local workers, the
# kernel bench (numpy + OpenCV + CUDA in one run), ncu of the default layout.
#   CONFIGS=default,sweep-raster-sil+coarse=4,... (profile_kernels.py: a layout and KernelConfig fields)
#   SIZES_E2E="128 384"  WORKERS="1 5"  FRAMES=20
#   SPINS="0 2" (workers: ms the coordinator and workers poll awake, common/netpoll.py)  SIZES_WORKERS="128"
#   trace: one local worker with --trace for each of SPINS, split by coordinator.bench.trace_report
#   BENCH=1 (0: skip the bench table)  BENCH_BATCHES=256,4096  NCU=1 (0: skip ncu)  CONFIG_NCU=sweep-raster-patch
#   source: ncu SourceCounters of the default layout, summarised by deploy/gpu/source_profile.py
#   filter: phalanx bench --filter (the particle filter's own arithmetic, this host's CPU)
#   halves: the default layouts' profile with each chamfer half alone (CONFIGS_HALVES)
#   options: compile-option variants of the defaults (CONFIGS_OPTIONS, e.g. sweep-raster-sil+max_registers=96)
#   experiment: table_4_2.toml --quick on CUDA, then the first trial of table_4_2_reduced.toml (k 3, 128 x 1,
#     the whole take) timed: the GPU trial time of README's "What a trial costs" (issue 19)
#   live: a 300-frame 5-camera 128 px take played from its folder at 30 and 100 fps into `phalanx live`,
#     constrained 1024 x 10 on CUDA, in process and through one local worker: rate and latency (issue 20)
#   STEPS="transport profile e2e tests workers trace bench ncu" (the default: all but source, filter, halves,
#   experiment and live, about 10
#   minutes with first compiles; one device call runs at most 10, so split it over two:
#   STEPS="transport e2e workers", then STEPS="profile tests bench ncu")
set -u
STEPS=" ${STEPS:-transport profile e2e tests workers trace bench ncu} "
want() { [[ "$STEPS" == *" $1 "* ]]; }
OUT=${OUT:-gpu-out}; mkdir -p "$OUT"
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1
log() { echo "### $*"; }
quiet() { grep -vE "^Module|^Warp|^ +(CUDA|Devices|\"|Kernel cache|/)|^\[worker"; }
e2e() {  # size workers [spin ms]
  log "end to end, 5 x 1024 x 10, ${1}px, $2 local workers (0: in process), spin ${3:-0} ms"
  timeout 75 python3 -m coordinator.bench --end-to-end --cameras 5 --particles 1024 --repeat 10 --size $1 \
    --frames ${FRAMES:-20} --device cuda --workers $2 --spin-ms ${3:-0} \
    --json "$OUT/e2e_${1}_w$2_s${3:-0}${TRACE:+_traced}.json" ${TRACE:+--trace "$TRACE"} \
    2>&1 | quiet | tail -11
}
log "device"; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; date -u; nproc
if want transport; then
log "transport: EVAL of 1024 poses -> RESULT for 5 cameras, stand-in worker"
timeout 90 python3 -m coordinator.bench --transport --json "$OUT/transport.json" 2>&1 | quiet
fi
if want profile; then
log "kernel profile (batch 4096 x 5, one launch, no graph)"
timeout 240 python3 deploy/gpu/profile_kernels.py --sizes 128,384 --metrics chamfer --repeats 5 \
  --configs "${CONFIGS:-sweep-raster-sil,sweep-raster-patch}" \
  --json "$OUT/prof.json" 2>&1 | grep -E "^ *[0-9]+ " | tee "$OUT/prof.txt"
fi
if want e2e; then
for s in ${SIZES_E2E:-128 384}; do e2e $s 0; done
fi
if want tests; then
log "correctness on CUDA"
timeout 300 python3 -m pytest -q -p no:cacheprovider -k cuda tests/test_pose_chamfer.py tests/test_pixel_bounds.py tests/test_polygon_records.py tests/test_raster.py tests/test_patch_walk.py tests/test_render.py 2>&1 | tail -2
fi
if want workers; then
for s in ${SIZES_WORKERS:-128}; do for w in ${WORKERS:-1 5}; do for sp in ${SPINS:-0 2}; do e2e $s $w $sp; done; done; done
fi
if want trace; then
for sp in ${SPINS:-0 2}; do
  rm -rf "$OUT/trace_s$sp"  # request ids start at 1 in every run: never mix two runs' marks
  TRACE="$OUT/trace_s$sp" e2e 128 1 $sp
  python3 -m coordinator.bench.trace_report "$OUT/trace_s$sp" --json "$OUT/trace_s$sp.json"
done
fi
if want bench && [ "${BENCH:-1}" = 1 ]; then
  log "kernel bench (device default layout), numpy + OpenCV + CUDA in one run"
  timeout 150 python3 -m coordinator.bench --sizes 128,384 --batches "${BENCH_BATCHES:-256,4096}" --devices cuda \
    --repeats 3 --json "$OUT/bench.json" 2>&1 | grep -E "^ *(size|128|384) "
fi
if want options; then
  log "compile-option variants of the defaults (batch 4096 x 5, one launch)"
  timeout 240 python3 deploy/gpu/profile_kernels.py --sizes 128,384 --metrics chamfer --repeats 5 \
    --configs "${CONFIGS_OPTIONS:-sweep-raster-sil,sweep-raster-sil+max_registers=96,sweep-raster-patch,sweep-raster-patch+fast_math=false}" \
    --json "$OUT/options.json" 2>&1 | grep -E "^ *[0-9]+ " | tee "$OUT/options.txt"
fi
if want filter; then
  log "the filter's own arithmetic an iteration (phalanx bench --filter)"
  timeout 120 python3 -m coordinator.bench --filter --frames 40 --repeats 5 --json "$OUT/filter.json" 2>&1 | grep " us "
fi
if want halves; then
  log "kernel profile of the defaults, each chamfer half alone (batch 4096 x 5, one launch)"
  timeout 200 python3 deploy/gpu/profile_kernels.py --sizes 128,384 --metrics chamfer,half_rendered,half_camera \
    --repeats 5 --configs "${CONFIGS_HALVES:-sweep-raster-sil,sweep-raster-patch}" --json "$OUT/halves.json" 2>&1 \
    | grep -E "^ *[0-9]+ " | tee "$OUT/halves.txt"
fi
if want source; then
  log "source-level profile of the default layout at 128 px (deploy/gpu/source_profile.py)"
  timeout 240 ncu --clock-control none -k regex:chamfer_sweep -c 1 --section SourceCounters \
    --section InstructionStats --import-source yes -o "$OUT/source" \
    python3 deploy/gpu/profile_kernels.py --ncu --configs "${CONFIG_NCU:-sweep-raster-patch}+lineinfo=true" > "$OUT/source_log.txt" 2>&1
  ncu -i "$OUT/source.ncu-rep" --page source --csv --print-source sass > "$OUT/source_sass.csv" 2>&1
  python3 deploy/gpu/source_profile.py "$OUT/source_sass.csv" --comparisons 20480 | tee "$OUT/source_profile.txt"
  rm -f "$OUT/source.ncu-rep"
fi
if want experiment; then
  # the takes and models go to a scratch folder (hundreds of MB); the trials' JSON come back
  scratch=$(mktemp -d)
  log "experiment: table_4_2.toml --quick on CUDA"
  timeout 240 python3 -m coordinator.cli experiment run experiments/table_4_2.toml --quick --out "$scratch/quick" \
    --device cuda 2>&1 | quiet | tail -4
  n=$(python3 -m coordinator.cli experiment run experiments/table_4_2_reduced.toml --out "$scratch/reduced" --count)
  log "experiment: trial 0 of $n of table_4_2_reduced.toml on CUDA (k 3, 128 x 1, the whole take)"
  /usr/bin/time -f "%e s wall for prepare + one trial" timeout 420 python3 -m coordinator.cli experiment run \
    experiments/table_4_2_reduced.toml --out "$scratch/reduced" --device cuda --chunk "0/$n" 2>&1 | quiet | tail -4
  mkdir -p "$OUT/experiment"
  for d in quick reduced; do
    [ -d "$scratch/$d/trials" ] && cp -r "$scratch/$d/trials" "$OUT/experiment/$d"
    [ -f "$scratch/$d/summary.md" ] && cp "$scratch/$d/summary.md" "$OUT/experiment/$d-summary.md"
  done
  python3 -c "import json, glob, sys; [print(f, {k: v for k, v in json.load(open(f)).items() if k in ('cell', 'trial', 'frames', 'comparisons', 'seconds', 'frames_per_second', 'accuracy', 'device')}) for f in sorted(glob.glob(sys.argv[1] + '/**/*.json', recursive=True))]" "$OUT/experiment"
  rm -rf "$scratch"
fi
if want live; then
  scratch=$(mktemp -d)
  python3 -m coordinator.cli synth "$scratch/take" --frames 300 --cameras 5 --size 128 --seed 4 > /dev/null 2>&1
  for fps in 30 100; do for w in 0 1; do
    log "live: the take at $fps fps, constrained 1024 x 10 on CUDA, $w local workers (0: in process)"
    timeout 120 python3 -m coordinator.cli live --source "$scratch/take" --fps $fps --init truth --model constrained \
      --particles 1024 --repeat 10 --device cuda $([ $w -gt 0 ] && echo --workers $w) \
      --publish tcp://127.0.0.1:5570 --out "$OUT/live_${fps}_w$w.npz" 2>&1 | grep "^live:"
  done; done
  rm -rf "$scratch"
fi
if want ncu && [ "${NCU:-1}" = 1 ]; then
  log "ncu of the default layout"
  timeout 60 ncu --clock-control none -k regex:"chamfer_sweep" --section LaunchStats --section Occupancy \
    --section SpeedOfLight --section WarpStateStats python3 deploy/gpu/profile_kernels.py --ncu --configs "${CONFIG_NCU:-sweep-raster-patch}" \
    > "$OUT/ncu.txt" 2>&1
  grep -E "^  [a-z_]+.*\(|Registers Per|Achieved Occupancy|Duration|Warp Cycles Per Issued|Active Threads" "$OUT/ncu.txt" | head -20
fi
