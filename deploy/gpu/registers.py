"""Registers, stack and spills of the chamfer kernels for a GPU architecture, without a GPU.

Compiles a layout's chamfer kernel (``KernelConfig.from_dict`` for a CUDA
device, fields changed with ``--set``) or a module's kernels to PTX with
``wp.compile_aot_module`` (NVRTC, which needs no driver) and assembles the
PTX with ``ptxas -v``, which prints what each kernel uses: the count that
decides how many blocks fit on a multiprocessor.

    python deploy/gpu/registers.py sweep-raster-patch sweep-raster-sil worker.kinematics --arch 90
    python deploy/gpu/registers.py sweep-raster-sil --set max_registers=96

ptxas must be on the PATH; a PTX newer than it understands is relabelled with
its own ISA version (``--ptx-version``, default 9.0 for CUDA 13.0's ptxas),
which is safe for these kernels (they use no newer instruction).
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("targets", nargs="+", help="a layout (sweep-raster-patch, ...) or a module (worker.kinematics)")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                    help="a KernelConfig field of the layouts' configs, e.g. max_registers=80")
    ap.add_argument("--block-dim", type=int, default=None, help="threads a block (default: the config's, else 32)")
    ap.add_argument("--arch", type=int, default=90, help="SM architecture (90: H100 / H200)")
    ap.add_argument("--ptx-version", default="9.0", help="the .version ptxas accepts")
    args = ap.parse_args()
    if shutil.which("ptxas") is None:
        print("registers.py: ptxas not found on the PATH", file=sys.stderr)
        return 2
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.config.verbose = False
    wp.init()
    # the targets as cubin_sizes.py reads them
    spec = importlib.util.spec_from_file_location("cubin_sizes", os.path.join(os.path.dirname(__file__),
                                                                              "cubin_sizes.py"))
    cubin_sizes = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cubin_sizes)
    settings = cubin_sizes.parse_settings(args.settings)
    with tempfile.TemporaryDirectory(prefix="phalanx-ptx-") as tmp:
        for name in args.targets:
            module, lanes = cubin_sizes.target_module(name, settings)
            wp.set_module_options({"block_dim": args.block_dim or lanes or 32}, module=module)
            for path in wp.compile_aot_module(module, arch=args.arch, use_ptx=True, module_dir=tmp):
                text = open(path, "rb").read().rstrip(b"\0").decode()
                text = re.sub(r"^\.version \S+", f".version {args.ptx_version}", text, count=1, flags=re.M)
                fixed = os.path.join(tmp, "fixed.ptx")
                with open(fixed, "w") as f:
                    f.write(text + "\n")
                run = subprocess.run(["ptxas", f"-arch=sm_{args.arch}", "-v", fixed, "-o", os.devnull],
                                     capture_output=True, text=True)
                if run.returncode:
                    print(run.stderr, file=sys.stderr)
                    return 1
                kernel = None
                for line in run.stderr.splitlines():
                    if "Compiling entry function" in line:
                        kernel = line.split("'")[1].split("_cuda_kernel")[0]
                    elif kernel and ("Used" in line or (
                            "spill" in line and " 0 bytes spill stores" not in line)):
                        print(f"{name}  {kernel:44s} {line.split('info    :')[-1].strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
