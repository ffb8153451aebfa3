set -u
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1
date -u
prof() {  # tag configs metrics, env before
  timeout 150 python3 deploy/gpu/profile_kernels.py --sizes 128,384 --metrics $3 --repeats 5 --configs $2 \
    --json $OUT/prof_$1.json 2>&1 | grep -E "^ *[0-9]+ |rror" | grep -v pose_prims | sed "s/^/$1 /"
}
PHALANX_PATCH_KEEP=0 prof k0w8 sweep-raster-sil:0:8:32,sweep-raster-patch:0:8:32 chamfer,half_camera
PHALANX_PATCH_KEEP=1 prof k1w8 sweep-raster-patch:0:8:32 chamfer
PHALANX_PATCH_KEEP=0 PHALANX_PATCH_WIDTH=16 prof k0w16 sweep-raster-patch:0:8:32 chamfer
date -u
timeout 200 python3 -m pytest -q -p no:cacheprovider -k "cuda and patch" tests/test_pose_chamfer.py tests/test_patch_walk.py 2>&1 | tail -2
timeout 100 ncu --clock-control none -k regex:patch_block -c 1 --section SpeedOfLight \
    --section InstructionStats --section MemoryWorkloadAnalysis --section WarpStateStats \
    python3 deploy/gpu/profile_kernels.py --ncu --ncu-metric half_camera --configs sweep-raster-patch:0:8:32 2>&1 \
    | grep -E "Duration|Executed Instructions  |L2 Cache Throughput|Local Memory Spilling Requests  |Warp Cycles Per Issued|Avg. Active Threads"
date -u
