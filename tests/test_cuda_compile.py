"""The CUDA code of the kernels compiles for an H100 (sm_90) on any machine:
Warp's NVRTC builds it without a GPU, so a kernel that only the GPU path
compiles (the block kernels, their tile operations) fails here instead of on
the GPU machine.  ``deploy/gpu/cubin_sizes.py`` compiles each kernel (a
layout's, with its CUDA defaults) or module in a process of its own, which keeps the compile's module settings out of the
other tests; the processes start when the run's tests are known
(``conftest.py``) and run beside the other tests."""
from __future__ import annotations

import json

import pytest
import warp as wp
from conftest import start_sm90_compile
from gpu_tools import load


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
    # started when the run's tests were known (conftest.py), on a core the tests leave idle
    proc, err = start_sm90_compile(target)
    stdout, _ = proc.communicate(timeout=600)
    err.seek(0)
    assert proc.returncode == 0, err.read()[-4000:]
    sizes = json.loads(stdout.strip().splitlines()[-1])
    for kernel in kernels:
        (size,) = [v for k, v in sizes.items() if k.startswith(kernel + "_")]
        assert size > 0, kernel
    if target.startswith("sweep-raster"):
        # a chamfer kernel (its whole walk inlined) is thousands of SASS instructions
        assert all(v > 1000 for v in sizes.values()), sizes


def test_cubin_sizes_refuses_what_is_no_elf64_image() -> None:
    with pytest.raises(ValueError, match="not an ELF64 image"):
        load("cubin_sizes").text_sizes(b"\x7fELF\x01" + bytes(60))
