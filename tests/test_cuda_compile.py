"""The CUDA code of the kernels compiles for an H100 (sm_90) on any machine:
Warp's NVRTC builds it without a GPU, so a kernel that only the GPU path
compiles (the block kernels, their tile operations) fails here instead of on
the GPU machine.  A subprocess keeps the compile's module settings out of the
other tests."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import warp as wp

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = r"""
import json, sys
import warp as wp
wp.config.quiet = True
wp.init()
import worker.compact_chamfer, worker.frame_tables, worker.sweep_chamfer
out = {}
for m in (worker.sweep_chamfer, worker.compact_chamfer, worker.frame_tables):
    # the block width the CUDA defaults launch with (block_chamfer.default_block_dim)
    wp.set_module_options({"block_dim": 32}, module=m)
    paths = wp.compile_aot_module(m, arch=90, use_ptx=False, module_dir=sys.argv[1])
    out[m.__name__] = [str(p) for p in paths]
print(json.dumps(out))
"""


def nvrtc_archs() -> tuple:
    wp.init()
    return tuple(getattr(wp._src.context.runtime, "nvrtc_supported_archs", None) or ())


@pytest.mark.skipif(90 not in nvrtc_archs(), reason="this Warp build cannot compile CUDA code for sm_90")
def test_worker_kernels_compile_for_sm90(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]
    built = json.loads(done.stdout.strip().splitlines()[-1])
    for module in ("worker.sweep_chamfer", "worker.compact_chamfer", "worker.frame_tables"):
        (cubin,) = built[module]
        assert cubin.endswith(".sm90.cubin")
        data = Path(cubin).read_bytes()
        assert data[:4] == b"\x7fELF"  # a CUDA binary is an ELF image
        if module == "worker.sweep_chamfer":
            sizes = cubin_sizes().text_sizes(data)
            for kernel in ("sweep_chamfer_kernel", "sweep_part_kernel", "sweep_ahead_kernel"):
                (size,) = [v for k, v in sizes.items() if k.startswith(kernel + "_")]
                # SASS instructions are 16 bytes; a block kernel is thousands of them
                assert size % 16 == 0 and size // 16 > 1000, (kernel, size)


def cubin_sizes():
    import importlib.util

    spec = importlib.util.spec_from_file_location("cubin_sizes", ROOT / "deploy" / "gpu" / "cubin_sizes.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cubin_sizes_refuses_what_is_no_elf64_image() -> None:
    with pytest.raises(ValueError, match="not an ELF64 image"):
        cubin_sizes().text_sizes(b"\x7fELF\x01" + bytes(60))
