"""The CUDA code of the kernels compiles for an H100 (sm_90) on any machine:
Warp's NVRTC builds it without a GPU, so a kernel that only the GPU path
compiles (the block kernels, their tile operations) fails here instead of on
the GPU machine.  ``deploy/gpu/cubin_sizes.py`` compiles each kernel (a
layout's, with its CUDA defaults) or module in a process of its own, which
keeps the compile's module settings out of the other tests."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import warp as wp
from gpu_tools import load

ROOT = Path(__file__).resolve().parents[1]


def nvrtc_archs() -> tuple:
    wp.init()
    return tuple(getattr(wp._src.context.runtime, "nvrtc_supported_archs", None) or ())


@pytest.mark.skipif(90 not in nvrtc_archs(), reason="this Warp build cannot compile CUDA code for sm_90")
@pytest.mark.parametrize(("target", "kernels"), [
    # the CUDA defaults: up to 256 px a side, and above
    ("sweep-raster-patch", ("chamfer_sweep_raster_patch",)),
    ("sweep-raster-sil", ("chamfer_sweep_raster_sil",)),
    # their variants with the candidates' forearms (ChamferSettings.forearm)
    ("sweep-raster-patch --forearm", ("chamfer_sweep_raster_patch_forearm",)),
    ("sweep-raster-sil --forearm", ("chamfer_sweep_raster_sil_forearm",)),
    ("worker.kinematics", ("records_kernel",)),
    ("worker.distance_transform", ("column_distance_kernel", "row_distance_kernel", "sat_rows_kernel",
                                   "sat_columns_kernel")),
])
def test_worker_kernels_compile_for_sm90(target: str, kernels: tuple[str, ...]) -> None:
    r = subprocess.run([sys.executable, str(ROOT / "deploy" / "gpu" / "cubin_sizes.py"), *target.split(), "--json"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    sizes = json.loads(r.stdout.strip().splitlines()[-1])
    for kernel in kernels:
        (size,) = [v for k, v in sizes.items() if k.startswith(kernel + "_")]
        assert size > 0, kernel
    if target.startswith("sweep-raster"):
        # a chamfer kernel (its whole walk inlined) is thousands of SASS instructions
        assert all(v > 1000 for v in sizes.values()), sizes


def test_cubin_sizes_refuses_what_is_no_elf64_image() -> None:
    with pytest.raises(ValueError, match="not an ELF64 image"):
        load("cubin_sizes").text_sizes(b"\x7fELF\x01" + bytes(60))
