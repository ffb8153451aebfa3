"""Static size of each CUDA kernel of a worker module, compiled here for sm_90.

Warp's NVRTC compiles without a GPU, so two versions of a kernel can be
compared on any machine before device time is spent: the number of SASS
instructions of each kernel (its ``.text`` section / 16 bytes).  A size says
nothing about speed; it says whether a change that should not touch a kernel's
code (a function split, a rename) did.

    python deploy/gpu/cubin_sizes.py worker.sweep_chamfer [--block-dim 32]
    PYTHONPATH=ab/measured:. python deploy/gpu/cubin_sizes.py worker.sweep_chamfer   # another copy first
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import struct
import sys
import tempfile

# after PYTHONPATH, so that another copy of a package can come first
sys.path.append(os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))


def text_sizes(cubin: bytes) -> dict[str, int]:
    """{kernel symbol: bytes of its .text section} of an ELF64 CUDA binary."""
    if cubin[:4] != b"\x7fELF" or cubin[4] != 2:
        raise ValueError("not an ELF64 image")
    (shoff,) = struct.unpack_from("<Q", cubin, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", cubin, 0x3A)

    def header(i: int) -> tuple:
        return struct.unpack_from("<IIQQQQIIQQ", cubin, shoff + i * shentsize)

    names_at = header(shstrndx)[4]
    sizes = {}
    for i in range(shnum):
        h = header(i)
        name = cubin[names_at + h[0]: cubin.index(b"\0", names_at + h[0])].decode()
        if name.startswith(".text."):
            sizes[name[len(".text."):]] = h[5]
    return sizes


def compile_sizes(module_name: str, block_dim: int = 32, arch: int = 90) -> tuple[str, dict[str, int]]:
    """(the module's file, {kernel: SASS instructions}) of ``module_name`` compiled for sm_``arch``
    with blocks of ``block_dim`` lanes (this process's module options change: run it alone)."""
    import warp as wp

    wp.config.quiet = True
    wp.init()
    module = importlib.import_module(module_name)
    wp.set_module_options({"block_dim": block_dim}, module=module)
    with tempfile.TemporaryDirectory() as folder:
        paths = wp.compile_aot_module(module, arch=arch, use_ptx=False, module_dir=folder)
        with open(paths[0], "rb") as f:
            sizes = text_sizes(f.read())
    return module.__file__, {name: size // 16 for name, size in sizes.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("module", help="e.g. worker.sweep_chamfer")
    ap.add_argument("--block-dim", type=int, default=32, help="lanes a block, as the launches use")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--json", action="store_true", help="print {kernel: instructions} as JSON")
    args = ap.parse_args(argv)
    path, sizes = compile_sizes(args.module, args.block_dim, args.arch)
    if args.json:
        print(json.dumps(sizes))
        return 0
    print(f"{path} (sm_{args.arch}, {args.block_dim} lanes a block): SASS instructions")
    for name, size in sorted(sizes.items()):
        print(f"  {name.split('_cuda_kernel')[0]:48s} {size:7,d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
