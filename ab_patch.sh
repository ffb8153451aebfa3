set -u
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1
date -u
for keep in 0 1; do
  PHALANX_PATCH_KEEP=$keep timeout 150 python3 deploy/gpu/profile_kernels.py --sizes 128,384 --metrics chamfer,half_camera \
    --repeats 5 --configs sweep-raster-sil:0:8:32,sweep-raster-patch:0:8:32 --json $OUT/prof_keep$keep.json 2>&1 \
    | grep -E "^ *[0-9]+ |rror" | sed "s/^/keep$keep /"
done
date -u
for keep in 0 1; do
  PHALANX_PATCH_KEEP=$keep timeout 100 ncu --clock-control none -k regex:patch_block -c 1 --section SpeedOfLight \
    --section InstructionStats --section MemoryWorkloadAnalysis --section WarpStateStats --section LaunchStats \
    python3 deploy/gpu/profile_kernels.py --ncu --ncu-metric half_camera --configs sweep-raster-patch:0:8:32 2>&1 \
    | grep -E "Duration|Executed Instructions  |L2 Cache Throughput|Local Memory Spilling Requests  |Warp Cycles Per Issued|Avg. Active Threads|Registers Per" \
    | sed "s/^/keep$keep /"
done
date -u
timeout 200 python3 -m pytest -q -p no:cacheprovider -k "cuda and patch" tests/test_pose_chamfer.py tests/test_patch_walk.py 2>&1 | tail -2
