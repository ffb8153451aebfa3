"""Registers, stack and spills of the chamfer kernels for a GPU architecture, without a GPU.

Compiles Warp modules to PTX with ``wp.compile_aot_module`` (NVRTC, which needs
no driver) and assembles the PTX with ``ptxas -v``, which prints what each
kernel uses: the count that decides how many blocks fit on a multiprocessor.
``PHALANX_MAX_REGISTERS`` and the other module options apply as on the GPU.

    python deploy/gpu/registers.py worker.sweep_chamfer worker.compact_chamfer --block-dim 32 --arch 90

ptxas must be on the PATH; a PTX newer than it understands is relabelled with
its own ISA version (``--ptx-version``, default 9.0 for CUDA 13.0's ptxas),
which is safe for these kernels (they use no newer instruction).
"""
from __future__ import annotations

import argparse
import importlib
import os
import re
import shutil
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("modules", nargs="+", help="Python modules holding the kernels, e.g. worker.sweep_chamfer")
    ap.add_argument("--block-dim", type=int, default=32, help="threads a block, as launch_tiled uses it")
    ap.add_argument("--arch", type=int, default=90, help="SM architecture (90: H100 / H200)")
    ap.add_argument("--ptx-version", default="9.0", help="the .version ptxas accepts")
    ap.add_argument("--serial", action="store_true", help="also list the CPU twins (*_serial_kernel)")
    args = ap.parse_args()
    if shutil.which("ptxas") is None:
        print("registers.py: ptxas not found on the PATH", file=sys.stderr)
        return 2
    import warp as wp

    wp.config.quiet = True
    wp.config.verbose = False
    wp.init()
    with tempfile.TemporaryDirectory(prefix="phalanx-ptx-") as tmp:
        for name in args.modules:
            importlib.import_module(name)
            wp.get_module(name).options["block_dim"] = args.block_dim
            for path in wp.compile_aot_module(name, arch=args.arch, use_ptx=True, module_dir=tmp):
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
                    elif kernel and (args.serial or "serial" not in kernel) and ("Used" in line or (
                            "spill" in line and " 0 bytes spill stores" not in line)):
                        print(f"{name}  {kernel:44s} {line.split('info    :')[-1].strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
